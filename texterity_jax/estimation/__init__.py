"""Continuous estimation: Levenberg-Marquardt on SE(2) factor graphs (``solver``), the factor residuals
(``factors``) and the sliding-window estimator-controller (``estimator``); ``gtsam_bridge`` poses the same
problems to GTSAM for comparison."""
