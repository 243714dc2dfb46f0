"""GA3C's rollouts: how each one stands or ended, and the network acting for a batch of them.

A plan rolls K copies of the policy out at once (:mod:`.ga3c_planner`); :class:`RolloutPolicy`
acts for all of them with one forward pass per step, and :class:`Rollout` is each one's state.
The cell-move rollouts are :mod:`.ga3c_cells`, the steering ones :mod:`.ga3c_steering`.
:func:`check_model_device` refuses a model for a device it was not trained for.
"""

from __future__ import annotations

import enum

import numpy as np
import torch

from ..errors import PlannerInputError
from .contract import PlanStatus

# Rollouts per plan: one batch of states per step; 4096 is 64 times the steering default. A steering
# rollout's insertion heading is part of the plan: 64 rollouts with half of them reversed make the
# plans smoother than RRT*'s on held-out patients, in 2D and 3D (docs/evaluation.md).
MAX_K = 4096
DEFAULT_K = {("grid", 2): 8, ("grid", 3): 8, ("steer", 2): 64, ("steer", 3): 64}
# Rollouts still running at this multiple of the first success's step count are dropped: they only
# cost forward passes, and the ranking never chose one that long (docs/benchmarks.md).
DROP_AFTER_FIRST_SUCCESS = 1.5


class Rollout(enum.Enum):
    """How one rollout of a plan stands or ended."""

    RUNNING = enum.auto()
    SUCCESS = enum.auto()               # reached the target
    INADMISSIBLE_MOVE = enum.auto()     # cell moves: the policy chose a move the environment refused
    LOOP = enum.auto()                  # cell moves: a cell visited loop_visits times
    DEAD_END = enum.auto()              # steering: no admissible bend
    STEP_LIMIT = enum.auto()
    DROPPED = enum.auto()               # still running at DROP_AFTER_FIRST_SUCCESS x the first success's steps
    NO_SAFE_LANDING = enum.auto()       # steering: reached, but no arc within κ_max lands on the target safely
    UNSAFE = enum.auto()                # reached, but its measured trajectory loses the clearance

    @property
    def reached(self) -> bool:
        return self in (Rollout.SUCCESS, Rollout.NO_SAFE_LANDING, Rollout.UNSAFE)

    def reason(self, max_steps: int, loop_visits: int) -> str:
        """The rollout's end in words (a plan's ``reason`` is its first rollout's)."""
        return {Rollout.RUNNING: "running", Rollout.SUCCESS: "success",
                Rollout.INADMISSIBLE_MOVE: "collision: the policy chose an inadmissible move",
                Rollout.LOOP: f"loop: a cell visited {loop_visits} times",
                Rollout.DEAD_END: "collision: no admissible bend (a dead end)",
                Rollout.STEP_LIMIT: f"step limit: {max_steps} steps without reaching the target",
                Rollout.DROPPED: f"dropped: {DROP_AFTER_FIRST_SUCCESS} times as long as the first successful rollout",
                Rollout.NO_SAFE_LANDING: "reached the target's neighbourhood, but no arc within the curvature limit "
                                         "lands on it keeping the catheter's clearance",
                Rollout.UNSAFE: "collision: the reached trajectory loses the catheter's clearance"}[self]



class RolloutPolicy:
    """The network acting for a batch of rollouts, one forward pass per step for those still running.

    * Only running rollouts are computed; an ended rollout's row is skipped, not recomputed.
    * Each step draws every rollout's randomness (its Gumbel noise for sampling at the temperature,
      its MC-dropout mask), running or not, from one stream seeded by the plan: a rollout's
      choices depend on the seed and its index, never on which other rollouts have ended.
    * Rollout 0 is the greedy one: the most probable move, without dropout.
    * A patch is a function of the cell and the target (the environment's ``patch_keys``), and the
      rollouts of a plan keep meeting in the same cells: each distinct patch goes through the
      convolutions once per plan (:meth:`ActorCritic.encode_patch`), and only the small recurrent
      part runs per rollout and step.
    """

    def __init__(self, network, batch: int, temperature: float, dropout: float, seed: int):
        self.network = network
        self.batch = batch
        self.temperature = temperature
        self.dropout = dropout
        self.rng = np.random.default_rng(seed)
        self.h = np.zeros((batch, network.lstm_size), np.float32)         # LSTM state per rollout
        self.c = np.zeros((batch, network.lstm_size), np.float32)
        self.encoding_rows: dict[int, int] = {}
        self.encodings = np.empty((4 * batch, network.fc.out_features), np.float32)

    def act(self, env, running: np.ndarray) -> np.ndarray:
        """(K,) actions; those of rollouts not in ``running`` are 0 (and unused)."""
        gumbel = self.rng.gumbel(size=(self.batch, env.action_count))
        keep = None
        if self.dropout > 0:
            draws = self.rng.random((self.batch, self.encodings.shape[1]), dtype=np.float32)
            keep = (draws[running] >= self.dropout) * np.float32(1.0 / (1.0 - self.dropout))
            if running[0] == 0:
                keep[0] = 1.0
        logits, _, (h, c) = self.network.step_encoded(
            torch.from_numpy(self._encodings(env, running)), torch.from_numpy(env.vector[running]),
            torch.from_numpy(env.action_mask[running]),
            (torch.from_numpy(self.h[running]), torch.from_numpy(self.c[running])),
            keep=None if keep is None else torch.from_numpy(keep))
        self.h[running], self.c[running] = h.numpy(), c.numpy()
        logits = logits.numpy()
        chosen = np.argmax(logits, axis=1)
        if self.batch > 1:
            sampled = np.argmax(logits / self.temperature + gumbel[running], axis=1)
            chosen = np.where(running == 0, chosen, sampled)
        actions = np.zeros(self.batch, np.int64)
        actions[running] = chosen
        return actions

    def _encodings(self, env, running: np.ndarray) -> np.ndarray:
        """(R, fc) encodings of the running rollouts' patches, computing only those not seen before."""
        rows = np.empty(len(running), np.int64)
        fresh = []
        for index, key in enumerate(env.patch_keys()[running].tolist()):
            row = self.encoding_rows.get(key)
            if row is None:
                row = self.encoding_rows[key] = len(self.encoding_rows)
                fresh.append(index)
            rows[index] = row
        if fresh:
            count = len(self.encoding_rows)
            if count > len(self.encodings):
                self.encodings = np.concatenate([self.encodings, np.empty_like(self.encodings)])
            self.encodings[count - len(fresh):count] = self.network.encode_patch(
                torch.from_numpy(env.patch[running[fresh]])).numpy()
        return self.encodings[rows]



def default_batch(planner, action_space: str, ndim: int) -> int:
    """The rollouts of one plan: 1 greedy, else the planner's ``k`` or the default for the model."""
    return 1 if planner.mode == "greedy" else (planner.k or DEFAULT_K[action_space, ndim])


def after_step(status: list, alive: np.ndarray, running: np.ndarray, moved: np.ndarray, terminated: np.ndarray,
               truncated: np.ndarray, connect) -> None:
    """A steering step's bookkeeping: a rollout that did not move is at a dead end; those that moved
    try their goal connection (``connect(rollouts)``), and where the environment ended an episode
    (its goal radius reached, or its step limit) the rollout ends too."""
    for rollout in running[~moved].tolist():
        status[rollout] = Rollout.DEAD_END
        alive[rollout] = False
    connect(running[moved])
    for rollout in running[moved].tolist():
        if alive[rollout] and (terminated[rollout] or truncated[rollout]):
            alive[rollout] = False
            status[rollout] = Rollout.NO_SAFE_LANDING if terminated[rollout] else Rollout.STEP_LIMIT


def past_drop(steps: int, first_success_step: int | None) -> bool:
    """Whether the rollouts still running are to be dropped (see ``DROP_AFTER_FIRST_SUCCESS``)."""
    return first_success_step is not None and steps >= DROP_AFTER_FIRST_SUCCESS * first_success_step


def plan_status(status: list[Rollout]) -> PlanStatus:
    """A failed plan's status from its rollouts' ends: reached but unsafe, all out of steps, or none."""
    if any(state.reached for state in status):
        return PlanStatus.INFEASIBLE
    if all(state is Rollout.STEP_LIMIT for state in status):
        return PlanStatus.TIMEOUT
    return PlanStatus.NO_SOLUTION


def running_rollouts(status: list[Rollout]) -> np.ndarray:
    return np.asarray([r for r, state in enumerate(status) if state is Rollout.RUNNING], np.int64)


def close_running(status: list[Rollout], first_success_step: int | None) -> None:
    """Rollouts still running when the loop ended: at the step limit, or dropped for length."""
    for rollout, state in enumerate(status):
        if state is Rollout.RUNNING:
            status[rollout] = Rollout.STEP_LIMIT if first_success_step is None else Rollout.DROPPED


def check_model_device(card: dict, device, path) -> float:
    """The device's κ_max, refused (with the model's range) when the model ``path`` (its card) was not
    trained for the device."""
    env = card.get("config", {}).get("env", {})
    kappa = float(device.kappa_max_per_mm)
    if env.get("kappa_range_per_mm"):
        low, high = (float(v) for v in env["kappa_range_per_mm"])
        trained = f"{low:g} to {high:g} mm^-1"
    else:
        # A model trained at one limit bends at any smaller one: its actions are fractions of
        # the limit, and it has bent at every fraction down to the smallest bend level.
        low, high = 0.0, float(env.get("kappa_max_per_mm", 0.0))
        trained = f"up to {high:g} mm^-1"
    if not (kappa > 0 and low * (1 - 1e-6) <= kappa <= high * (1 + 1e-6)):
        raise PlannerInputError(f"the GA3C model '{path}' was trained for kappa_max {trained}; the device's is "
                                f"{kappa:g} mm^-1 (plan with --planner lattice or arcs, or train a model for it)")
    rates = env.get("curvature_rate_range_per_mm2")
    if device.ramped and not rates:
        # Its arcs change curvature at once; ramped afterwards, its paths are no longer the policy's.
        raise PlannerInputError(f"the GA3C model '{path}' was trained for curves whose curvature may jump (no "
                                f"curvature rate bound, no straight entry); the device bounds the rate at "
                                f"{device.rate_per_mm2:g} mm^-2 with a {device.straight_entry_mm:g} mm straight "
                                "entry (plan with --planner arcs or lattice, or with a model trained for rates)")
    if rates:
        low, high = (float(v) for v in rates)
        if not device.ramped:
            raise PlannerInputError(f"the GA3C model '{path}' steers a curvature that ramps (trained for rates "
                                    f"{low:g} to {high:g} mm^-2); the device's curvature may jump (give it "
                                    "--max-curvature-rate, or plan with the steering model)")
        if not low * (1 - 1e-6) <= device.rate_per_mm2 <= high * (1 + 1e-6):
            raise PlannerInputError(f"the GA3C model '{path}' was trained for curvature rates {low:g} to {high:g} "
                                    f"mm^-2; the device's is {device.rate_per_mm2:g} mm^-2 (plan with --planner "
                                    "lattice or arcs, or train a model for it)")
    diameters = card.get("config", {}).get("catheter_diameters_mm")
    if diameters and not min(diameters) - 1e-6 <= device.diameter_mm <= max(diameters) + 1e-6:
        raise PlannerInputError(f"the GA3C model '{path}' was trained for catheter diameters {min(diameters):g} to "
                                f"{max(diameters):g} mm; the device's is {device.diameter_mm:g} mm")
    return kappa
