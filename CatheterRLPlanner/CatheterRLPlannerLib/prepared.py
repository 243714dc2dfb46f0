"""A per-object preparation cache, one object at a time (a planner's arrays for its grid, the
renderer's surfaces). It is on the foundation floor because both the renderer and the planners,
which sit above it, use it."""


class PreparedGrids:
    """A per-grid preparation (a planner's, the renderer's surfaces), kept for the grid it was made
    for, one grid at a time.

    ``get(grid, build)`` returns the prepared value of ``grid``, building it with ``build(grid)``
    only when the grid is new; the grid object itself is the key (held, so its id is never reused).
    """

    def __init__(self) -> None:
        self._grid = None
        self._value = None
        self.builds = 0

    def get(self, grid, build):
        if self._grid is not grid:
            self._value = build(grid)
            self._grid = grid
            self.builds += 1
        return self._value


__all__ = ["PreparedGrids"]
