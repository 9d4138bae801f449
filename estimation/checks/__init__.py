"""Cross-checks: plain Gauss-Newton loops that the GTSAM estimator (``calibrate``) is
checked against, kept apart from the production code.

``reference``: Gauss-Newton on g by eq. 19, one data set, the yardstick of the calibrator;
``batched``: the same on many simulated data sets at once (the Monte Carlo's estimator);
``joint``: the full joint problem of eq. 12 and 17 with every pose's unknowns kept, by a
constrained Gauss-Newton on a GTSAM graph and by scipy's least squares, the independent
check of the redundancy-matrix elimination (eq. 15-20).
"""
