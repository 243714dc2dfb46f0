"""Meeting rollouts (planning.meetings): the search, the join, and the planner using them."""

import math

import numpy as np
import pytest

from CatheterRLPlannerLib.planning import PlanningProblem, make_planner
from CatheterRLPlannerLib.planning import ga3c_planner
from CatheterRLPlannerLib.planning.meetings import MeetingSearch, join_at_meeting
from CatheterRLPlannerLib.anatomy.synthetic import synthetic_map


def _brute_force_meetings(positions, headings, last, forward_count, spacing, max_gap_mm, max_angle_deg):
    """Per (forward, reversed) pair the best (score, i, j) over all trail points but the two starts
    (the entry and the target are no meeting), or None."""
    best = {}
    for f in range(forward_count):
        for r in range(forward_count, positions.shape[1]):
            found = None
            for i in range(last[f] + 1):
                for j in range(last[r] + 1):
                    if i == j == 0:
                        continue
                    gap = np.linalg.norm((positions[i, f] - positions[j, r]) * spacing)
                    alignment = -float(headings[i, f] @ headings[j, r])
                    if gap > max_gap_mm or alignment < math.cos(math.radians(max_angle_deg)):
                        continue
                    score = gap / max_gap_mm + math.acos(min(1.0, alignment)) / math.radians(max_angle_deg)
                    if found is None or score < found[0]:
                        found = (score, i, j)
            best[f, r] = found
    return best


@pytest.mark.parametrize("ndim", [2, 3])
def test_meeting_search_finds_the_best_meeting_of_every_pair(ndim):
    rng = np.random.default_rng(ndim)
    batch, forward_count, steps = 7, 3, 12
    spacing = np.array([1.0, 1.5, 2.0][:ndim])
    search = MeetingSearch(batch, forward_count, steps, spacing, max_gap_mm=3.0, max_angle_deg=40.0)
    ended_at = rng.integers(3, steps + 1, batch)             # rollouts end at different steps
    ended_at[0] = steps
    positions = np.cumsum(rng.normal(scale=0.8, size=(steps + 1, batch, ndim)), axis=0)
    headings = rng.normal(size=(steps + 1, batch, ndim))
    headings /= np.linalg.norm(headings, axis=2, keepdims=True)
    for step in range(steps + 1):
        moved = (step <= ended_at) if step else np.ones(batch, bool)
        # An ended rollout's tip stays where it ended, as the environment leaves it.
        tips = positions[np.minimum(step, ended_at), np.arange(batch)]
        tip_headings = headings[np.minimum(step, ended_at), np.arange(batch)]
        search.record(step, tips, tip_headings, moved)
    assert np.array_equal(search.last, ended_at)
    expected = _brute_force_meetings(positions, headings, ended_at, forward_count, spacing, 3.0, 40.0)
    met = {(f, r): (i, j) for f, r, i, j in search.best(batch * batch)}
    assert search.pairs == sum(value is not None for value in expected.values()) == len(met)
    assert search.pairs > 0
    for (f, r), value in expected.items():
        if value is None:
            assert (f, r) not in met
        else:
            assert met[f, r] == value[1:]
            assert search.score[f, r - forward_count] == pytest.approx(value[0])
    scores = [search.score[f, r - forward_count] for f, r, _, _ in search.best(batch * batch)]
    assert scores == sorted(scores)
    assert len(search.best(2)) == min(2, search.pairs)


def test_join_closes_the_gap_and_keeps_both_ends():
    spacing = np.array([1.0, 1.0, 1.0])
    forward = np.stack([np.arange(0, 31, 1.0), np.zeros(31), np.zeros(31)], axis=1)         # along +x
    backward = np.stack([np.arange(60, 28, -1.0), np.full(32, 1.5), np.zeros(32)], axis=1)   # from x=60 back
    path, moved = join_at_meeting(forward, backward, 30, 30, spacing, blend_mm=10.0)
    assert np.allclose(path[0], forward[0]) and np.allclose(path[-1], backward[0])
    steps = np.linalg.norm(np.diff(path, axis=0), axis=1)
    assert steps.max() < 1.2                               # no jump where the gap was
    meeting = len(forward) - 1
    assert np.allclose(path[meeting], [30.0, 0.75, 0.0])   # each side moved half of the gap
    # Only the last 10 mm of each side moved; the moved stretch covers them and the segments into them.
    changed = np.flatnonzero(np.any(np.abs(path - np.vstack([forward, backward[:31][::-1][1:]])) > 1e-12, axis=1))
    assert changed.min() >= meeting - 10 and changed.max() <= meeting + 10
    first = int(np.flatnonzero(np.all(np.isclose(path, moved[0]), axis=1))[0])
    assert first <= changed.min() - 1 and first + len(moved) - 1 >= changed.max() + 1
    assert np.allclose(path[first:first + len(moved)], moved)
    # A meeting at the entry itself: only the reversed side moves, and the entry stays.
    at_entry, _ = join_at_meeting(forward, np.stack([np.arange(5, -1, -1.0), np.full(6, 0.5), np.zeros(6)], 1), 0, 5,
                                  spacing, blend_mm=10.0)
    assert np.allclose(at_entry[0], forward[0]) and np.allclose(at_entry[-1], [5.0, 0.5, 0.0])


def test_meeting_rollouts_plan_a_path_from_the_entry_to_the_target(tmp_path, straight_steering_model, monkeypatch):
    """A policy that never bends: forward rollout 0 and reversed rollout 4 run on the straight line
    from each end and meet half way, long before either reaches the other end."""
    model = straight_steering_model(tmp_path, 3)
    grid = synthetic_map((40, 40, 40), seed=0, obstacle_fraction=0.0)
    start, goal = (4, 20, 20), (33, 24, 20)
    problem = PlanningProblem(grid, start, goal, seed=1)
    monkeypatch.setattr(ga3c_planner, "MEETING_PAIRS", 1)
    met = make_planner("ga3c", model_path=model, k=8).solve(problem)
    assert met.success, met.reason
    assert met.stats["meeting_pairs"] >= 1 and "chosen_meeting" in met.stats
    chosen = met.stats["chosen_meeting"]
    assert chosen["forward_rollout"] < 4 <= chosen["reversed_rollout"]
    points = met.waypoints_ijk
    assert np.allclose(points[0], start) and np.allclose(points[-1], goal)
    run_through = make_planner("ga3c", model_path=model, k=8, meet=False).solve(problem)
    assert run_through.success and "chosen_rollout" in run_through.stats
    assert run_through.stats["meeting_pairs"] is None
    assert met.stats["steps"] < 0.75 * run_through.stats["steps"]
    # The chosen straight pair: the path is the straight line, entry to target.
    if chosen == {"forward_rollout": 0, "reversed_rollout": 4, **{k: chosen[k] for k in ("forward_steps",
                                                                                        "reversed_steps")}}:
        direction = (np.asarray(goal) - np.asarray(start)) / np.linalg.norm(np.subtract(goal, start))
        offsets = points - np.asarray(start)
        assert np.abs(offsets - np.outer(offsets @ direction, direction)).max() < 1e-6
    # Without reversed rollouts there is nothing to meet.
    forward_only = make_planner("ga3c", model_path=model, k=8, reversed_fraction=0.0).solve(problem)
    assert forward_only.stats["meeting_pairs"] is None and "chosen_rollout" in forward_only.stats
    # A plan is a function of its problem and seed.
    again = make_planner("ga3c", model_path=model, k=8).solve(problem)
    assert np.array_equal(again.waypoints_ijk, points)


def test_rollouts_run_on_until_a_meeting_is_feasible(tmp_path, straight_steering_model, monkeypatch):
    """With no path feasible enough to stop at, the rollouts run to their ends, and the plan is the
    best of the meetings and the finished rollouts: never worse than running them through."""
    from CatheterRLPlannerLib.trajectory import evaluate_path

    model = straight_steering_model(tmp_path, 3)
    grid = synthetic_map((40, 40, 40), seed=0, obstacle_fraction=0.0)
    problem = PlanningProblem(grid, (4, 20, 20), (33, 24, 20), seed=1)
    monkeypatch.setattr(ga3c_planner, "MEETING_PAIRS", 1)
    stopped = make_planner("ga3c", model_path=model, k=8).solve(problem)
    monkeypatch.setattr(ga3c_planner, "MEETING_FEASIBLE_INDEX", -1.0)
    ran_on = make_planner("ga3c", model_path=model, k=8).solve(problem)
    through = make_planner("ga3c", model_path=model, k=8, meet=False).solve(problem)
    assert stopped.stats["steps"] < ran_on.stats["steps"] == through.stats["steps"]
    assert ran_on.success and ran_on.stats["meeting_pairs"] > stopped.stats["meeting_pairs"]

    def index(result):
        return evaluate_path(result.waypoints_ras, grid)[1].smoothness_index

    assert index(ran_on) <= index(through) + 1e-9


def _vessel_grid_3d(vessels: np.ndarray, radius_mm: float):
    """A 3D grid of 1 mm cells whose only obstacles are these vessel cells."""
    from CatheterRLPlannerLib.anatomy.grid import assemble_grid

    empty = np.zeros(vessels.shape, bool)
    return assemble_grid({"outside_brain": empty, "vessels": vessels, "cst": empty}, None, np.eye(4), radius_mm, {},
                         entry_min_height_mm=None)


def test_meeting_joins_that_lose_clearance_are_not_candidates(tmp_path, straight_steering_model):
    """Two straight trails side by side 'meet' across a gap; a vessel in the gap makes the join unsafe."""
    planner = make_planner("ga3c", model_path=straight_steering_model(tmp_path, 3), k=2)
    trails = MeetingSearch(2, 1, 4, np.ones(3), max_gap_mm=8.0, max_angle_deg=30.0)
    heading = np.array([[1.0, 0, 0], [-1.0, 0, 0]])
    for step in range(4):
        trails.record(step, np.array([[4.0 + step, 20, 20], [7.0 - step, 26, 20]]), heading, np.ones(2, bool))
    assert trails.pairs == 1
    vessels = np.zeros((40, 40, 40), bool)
    free = planner.meeting_paths(_vessel_grid_3d(vessels, 0.5), trails)
    assert len(free) == 1 and all(path is not None for path in free.values())       # free: the join is safe
    vessels[:, 23, 20] = True                                             # a vessel between the two trails
    blocked = planner.meeting_paths(_vessel_grid_3d(vessels, 0.5), trails)
    assert list(blocked) == list(free) and all(path is None for path in blocked.values())
    assert planner.meeting_paths(_vessel_grid_3d(vessels, 0.5), trails, tried=blocked) == {}   # never redone
