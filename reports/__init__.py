"""Covariance and observability reports: HTML with embedded figures, PNG and CSV."""
