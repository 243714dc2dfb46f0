"""The paper's evaluation protocol: leave-one-out pairs, every planner, metrics, tests and reports."""
