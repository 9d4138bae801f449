"""Workspace boxes: the (n, 2) [low, high] rows of a family's ``scenario["workspace"]``
(poses, positions or platform states), their corners and uniform samples."""

from __future__ import annotations

import numpy as np


def box_corners(box: np.ndarray) -> np.ndarray:
    """The 2^n corners (2^n, n) of a box (n, 2), the last coordinate varying fastest."""
    box = np.asarray(box, float)
    return np.stack(np.meshgrid(*box, indexing="ij"), -1).reshape(-1, len(box))


def box_samples(box: np.ndarray, K: int, seed: int | None = 0, corners: bool = False) -> np.ndarray:
    """K points (K, n) drawn uniformly over a box (n, 2); ``corners=True`` puts its 2^n
    corners first (then at least 2^n points)."""
    box = np.asarray(box, float)
    out = box[:, 0] + (box[:, 1] - box[:, 0]) * np.random.default_rng(seed).random((K, len(box)))
    if corners:
        out = np.concatenate([box_corners(box), out])[: max(K, 2 ** len(box))]
    return out
