"""Typed errors of the core library.

Every error raised on bad input is a :class:`PlannerInputError`; its message names the problem and
what to do about it, so the CLI can print it as one line and exit with code 2.
"""


class CatheterPlannerError(Exception):
    """Base class of every error this library raises on purpose."""


class PlannerInputError(CatheterPlannerError, ValueError):
    """The caller gave input the library cannot use. The message says how to fix it."""


class InputReadError(PlannerInputError):
    """A file or folder could not be read as the kind of data it was given as."""


class InvalidImageError(PlannerInputError):
    """An image was read but its content is unusable (NaNs, wrong dimension, empty)."""


class NoOverlapError(PlannerInputError):
    """Inputs that must share physical space do not overlap."""


class EmptyMaskError(PlannerInputError):
    """A threshold or label selection left no voxel."""


class OutsideGridError(PlannerInputError):
    """A point lies outside the grid's physical extent."""


class InObstacleError(PlannerInputError):
    """A point that must be free lies inside an obstacle or its safety margin."""


class UnreachableError(PlannerInputError):
    """No admissible path connects the entry to the target."""


class TrainingFailedError(CatheterPlannerError):
    """A training run failed (its threads or agents kept failing); no model was exported."""
