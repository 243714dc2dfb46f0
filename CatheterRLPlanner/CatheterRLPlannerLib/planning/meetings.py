"""Meeting rollouts: a forward steering trail joined to a reversed one where the two meet.

Half of a steering plan's rollouts run from the target back to the entry (``reversed_fraction``).
A forward trail and a reversed trail that pass within a small gap of each other, heading the same
way (the reversed tip's heading turned around), make a whole path: the forward trail from the
entry to the meeting point, then the reversed trail from there back to the target. The rollouts
then only have to cover about half of the way each, and one plan has up to (K/2)^2 such pairs to
choose from instead of K finished rollouts.

:class:`MeetingSearch` keeps every rollout's trail and, after each step, checks the points the
step added against the other direction's trails, keeping per (forward, reversed) pair the best
meeting found so far: the smallest ``gap / max_gap + angle / max_angle``. :func:`join_at_meeting`
closes the meeting's gap by moving each side's last stretch half of the way with a smoothstep
weight, as the landing on the target does, so that both ends of the path stay where they were.
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True)
def _update_meetings(positions, headings, step, last, low, high, forward_count, spacing, max_gap_mm, min_cos,
                     max_angle_rad, score, meeting_at):
    """Pairs involving the trail points added at ``step``; returns how many pairs met for the first time.

    positions, headings: (S + 1, K, D) tips (grid indices) and unit headings (physical) per step;
    last: (K,) each rollout's last valid trail index; low, high: (K, D) the bounding box of each
    trail (a trail whose box is farther than the gap from a new point cannot meet it, and most are,
    until the rollouts approach each other); score: (F, K - F) best meeting score per pair, inf
    before the first; meeting_at: (F, K - F, 2) its (forward index, reversed index).
    """
    rollouts, ndim = positions.shape[1], positions.shape[2]
    max_gap_sq = max_gap_mm * max_gap_mm
    new_pairs = 0
    for f in range(forward_count):
        for r in range(forward_count, rollouts):
            pair = r - forward_count
            before = score[f, pair]
            # The forward point added now against the whole reversed trail, then the reversed point
            # added now against the forward trail before this step (the (step, step) pair is in the first).
            for side in range(2):
                new, other = (f, r) if side == 0 else (r, f)
                if last[new] < step:
                    continue
                box_gap_sq = 0.0
                for axis in range(ndim):
                    x = positions[step, new, axis]
                    outside = max(low[other, axis] - x, x - high[other, axis], 0.0) * spacing[axis]
                    box_gap_sq += outside * outside
                if box_gap_sq > max_gap_sq:
                    continue
                other_end = min(last[other], step if side == 0 else step - 1)
                for index in range(other_end + 1):
                    gap_sq = 0.0
                    alignment = 0.0
                    for axis in range(ndim):
                        d = (positions[step, new, axis] - positions[index, other, axis]) * spacing[axis]
                        gap_sq += d * d
                        alignment -= headings[step, new, axis] * headings[index, other, axis]
                    if gap_sq > max_gap_sq or alignment < min_cos:
                        continue
                    value = math.sqrt(gap_sq) / max_gap_mm + math.acos(min(1.0, alignment)) / max_angle_rad
                    if value < score[f, pair]:
                        score[f, pair] = value
                        meeting_at[f, pair, 0] = step if side == 0 else index
                        meeting_at[f, pair, 1] = index if side == 0 else step
            if before == np.inf and score[f, pair] < np.inf:
                new_pairs += 1
    return new_pairs


class MeetingSearch:
    """The trails of a plan's rollouts (the first ``forward_count`` forward, the rest reversed) and,
    when ``find_meetings``, the best meeting of every (forward, reversed) pair."""

    def __init__(self, batch: int, forward_count: int, max_steps: int, spacing_mm, max_gap_mm: float,
                 max_angle_deg: float, find_meetings: bool = True):
        ndim = len(spacing_mm)
        self.forward_count = forward_count
        self.find_meetings = find_meetings and 0 < forward_count < batch
        self.spacing_mm = np.asarray(spacing_mm, np.float64)
        self.max_gap_mm = float(max_gap_mm)
        self.max_angle_rad = math.radians(max_angle_deg)
        self.positions = np.zeros((max_steps + 1, batch, ndim))
        self.headings = np.zeros((max_steps + 1, batch, ndim))
        self.last = np.zeros(batch, np.int64)
        self.low = np.full((batch, ndim), np.inf)
        self.high = np.full((batch, ndim), -np.inf)
        self.score = np.full((forward_count, batch - forward_count), np.inf)
        self.meeting_at = np.zeros((forward_count, batch - forward_count, 2), np.int64)
        self.pairs = 0

    def record(self, step: int, positions: np.ndarray, headings: np.ndarray, moved: np.ndarray) -> None:
        """The tips after ``step`` steps ((K, D) grid indices and unit headings); ``moved`` (K,) says
        which rollouts took that step (an ended rollout's trail ends where it ended). The two
        starts (step 0 of both) are no meeting: every later pair of trail points is checked once."""
        self.positions[step] = positions
        self.headings[step] = headings
        self.last[moved] = step
        self.low[moved] = np.minimum(self.low[moved], positions[moved])
        self.high[moved] = np.maximum(self.high[moved], positions[moved])
        if step == 0 or not self.find_meetings:
            return
        self.pairs += _update_meetings(self.positions, self.headings, step, self.last, self.low, self.high,
                                       self.forward_count,
                                       self.spacing_mm, self.max_gap_mm, math.cos(self.max_angle_rad),
                                       self.max_angle_rad, self.score, self.meeting_at)

    def best(self, count: int) -> list[tuple[int, int, int, int]]:
        """Up to ``count`` meetings, best first: (forward rollout, reversed rollout, forward trail
        index, reversed trail index)."""
        flat = np.flatnonzero(np.isfinite(self.score.ravel()))
        flat = flat[np.argsort(self.score.ravel()[flat], kind="stable")][:count]
        meetings = []
        for index in flat:
            f, pair = divmod(int(index), self.score.shape[1])
            i, j = self.meeting_at[f, pair]
            meetings.append((f, self.forward_count + pair, int(i), int(j)))
        return meetings

    def trail(self, rollout: int) -> np.ndarray:
        """(n, D) the rollout's tips from its start to its last step."""
        return self.positions[:self.last[rollout] + 1, rollout]


def join_at_meeting(forward_trail: np.ndarray, reversed_trail: np.ndarray, forward_index: int, reversed_index: int,
                    spacing_mm, blend_mm: float) -> tuple[np.ndarray, np.ndarray]:
    """The path entry -> meeting -> target, and the stretch of it the join moved (for a clearance check).

    The forward trail up to ``forward_index``, then the reversed trail from ``reversed_index`` back
    to its start. The gap between the two meeting points is closed by moving each side's last
    ``blend_mm`` (or its whole length, when shorter) by a share of the gap that grows from 0 to
    its full value at the meeting with a smoothstep; each side takes a share proportional to that
    length, so the entry and the target stay fixed.
    """
    spacing = np.asarray(spacing_mm, float)
    front = np.array(forward_trail[:forward_index + 1], float)
    back = np.array(reversed_trail[:reversed_index + 1][::-1], float)         # meeting point -> target
    gap = back[0] - front[-1]
    front_arc = _arc_lengths(front, spacing)
    back_arc = _arc_lengths(back[::-1], spacing)[::-1]                       # distance to the target
    front_blend, back_blend = min(blend_mm, front_arc[-1]), min(blend_mm, back_arc[0])
    total = front_blend + back_blend
    if total <= 0.0:
        raise ValueError("a meeting needs a trail on at least one side")
    front_share, back_share = front_blend / total, back_blend / total
    front_weight = _ramp(front_arc - (front_arc[-1] - front_blend), front_blend)
    back_weight = _ramp(back_arc - (back_arc[0] - back_blend), back_blend)
    front += (front_share * front_weight)[:, None] * gap
    back -= (back_share * back_weight)[:, None] * gap
    path = np.vstack([front, back[1:]])
    first_moved = max(int(np.argmax(front_weight > 0)) - 1, 0) if front_share > 0 else len(front) - 1
    last_moved = len(front) - 1 + (int(np.flatnonzero(back_weight > 0)[-1]) + 1 if back_share > 0 else 0)
    return path, path[first_moved:min(last_moved, len(path) - 1) + 1]


def _arc_lengths(points: np.ndarray, spacing: np.ndarray) -> np.ndarray:
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(points, axis=0) * spacing, axis=1))])


def _ramp(distance_mm: np.ndarray, length_mm: float) -> np.ndarray:
    """Smoothstep from 0 (``distance_mm`` <= 0) to 1 (>= ``length_mm``); 1 at the meeting point."""
    if length_mm <= 0.0:
        return np.zeros_like(distance_mm)
    x = np.clip(distance_mm / length_mm, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)
