"""Reference trajectories sampled at the control times (see ``base.TrajectorySamples``)."""
from .base import TrajectorySamples
from .periodic import (TRAJECTORY_KINDS, circle_2d, circle_3d, double_eight, figure8,
                       sample_trajectory)
from .polynomial import min_snap_coeffs, sample_min_snap

__all__ = [
    "TrajectorySamples", "TRAJECTORY_KINDS", "circle_2d", "circle_3d", "figure8", "double_eight",
    "sample_trajectory", "min_snap_coeffs", "sample_min_snap",
]
