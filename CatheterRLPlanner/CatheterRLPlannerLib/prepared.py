"""A per-object preparation cache, a few objects at a time (a planner's arrays for its grid, the
renderer's surfaces). It is on the foundation floor because both the renderer and the planners,
which sit above it, use it."""

# A grid and the margins-raised versions a batch shares (plans again after an exact margin check)
# are prepared side by side.
CAPACITY = 9


class PreparedGrids:
    """Per-grid preparations (a planner's, the renderer's surfaces), kept for the last
    :data:`CAPACITY` grids they were made for.

    ``get(grid, build)`` returns the prepared value of ``grid``, building it with ``build(grid)``
    only when the grid is new; the grid object itself is the key (held, so its id is never reused).
    """

    def __init__(self, capacity: int = CAPACITY) -> None:
        self._entries: list[tuple[object, object]] = []
        self._capacity = capacity
        self.builds = 0

    def get(self, grid, build):
        for index, (held, value) in enumerate(self._entries):
            if held is grid:
                if index:                              # the most recent first
                    self._entries.insert(0, self._entries.pop(index))
                return value
        value = build(grid)
        self.builds += 1
        self._entries.insert(0, (grid, value))
        del self._entries[self._capacity:]
        return value


__all__ = ["PreparedGrids"]
