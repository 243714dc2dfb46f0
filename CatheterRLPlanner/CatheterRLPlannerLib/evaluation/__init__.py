"""Stage 3 of the pipeline: curvilinear trajectories, their metrics, and the evaluation protocol."""

from .trajectory import DEFAULT_KAPPA_MAX_PER_MM, TrajectoryMetrics, curvilinear_trajectory, evaluate_path, trajectory_metrics

__all__ = ["DEFAULT_KAPPA_MAX_PER_MM", "TrajectoryMetrics", "curvilinear_trajectory", "evaluate_path",
           "trajectory_metrics"]
