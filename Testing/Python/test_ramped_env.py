"""The steering environment whose curvature ramps at a bounded rate (rl.ramped_env)."""

import numpy as np
import pytest

from CatheterRLPlannerLib.anatomy.synthetic import synthetic_map
from CatheterRLPlannerLib.errors import PlannerInputError
from CatheterRLPlannerLib.rl.env_base import EnvConfig
from CatheterRLPlannerLib.rl.environments import make_env
from CatheterRLPlannerLib.rl.ramped_env import RampedSteeringEnv
from CatheterRLPlannerLib.space.ramps import RAMP_SUB_MM, entry_state, integrate_knots, primitive_knots
from CatheterRLPlannerLib.trajectory import curvature_rates, menger_curvature

RATES = (0.0005, 0.005)


def _config(ndim, **overrides):
    values = dict(ndim=ndim, action_space="steer", observation="egocentric", start_region="free",
                  target_region="free", kappa_range_per_mm=(0.005, 0.05), observe_device=True, connect_goal=True,
                  hard_starts=True, bend_levels=(0.25, 0.5, 1.0), curvature_rate_range_per_mm2=RATES)
    values.update(overrides)
    return EnvConfig(**values)


def _grid(ndim):
    return synthetic_map((40, 44) if ndim == 2 else (24, 26, 22), seed=ndim, obstacle_fraction=0.1)


def _random_steps(env, steps, seed):
    """Step with random admissible actions; yields (before, after) copies of the tip's state."""
    rng = np.random.default_rng(seed)
    for _ in range(steps):
        before = {name: getattr(env, name).copy() for name in ("frame", "curvature", "depth", "rate", "kappa")}
        actions = (rng.random(env.action_mask.shape) * env.action_mask).argmax(axis=1)
        _, _, terminated, truncated, _ = env.step(actions)
        yield before, terminated | truncated


@pytest.mark.parametrize("ndim", [2, 3])
def test_every_step_keeps_the_rate_and_the_limit_and_the_frame(ndim):
    env = make_env([_grid(ndim)], 64, _config(ndim), seed=5)
    assert isinstance(env, RampedSteeringEnv)
    assert env.vector.shape[1] == _config(ndim).vector_size
    assert np.all((env.rate >= RATES[0]) & (env.rate <= RATES[1]))
    assert np.all(env.curvature == 0.0)                  # episodes start straight
    moved = 0
    for before, ended in _random_steps(env, 120, seed=1):
        kept = ~ended
        change = np.linalg.norm(env.curvature[kept] - before["curvature"][kept], axis=1)
        assert np.all(change <= before["rate"][kept] * env.step_mm * (1 + 1e-9) + 1e-12)
        assert np.all(np.linalg.norm(env.curvature, axis=1) <= env.kappa * (1 + 1e-9))
        assert np.allclose(env.depth[kept], before["depth"][kept] + env.step_mm)
        # The tip's position is its frame's, and the frame stays orthonormal.
        frames = env.frame[kept]
        spacing = env.maps.spacing[env.map_id[kept]]
        assert np.allclose(env.position[kept, :ndim] * spacing[:, :ndim], frames[:, :ndim], atol=1e-9)
        t, u, v = frames[:, 3:6], frames[:, 6:9], frames[:, 9:12]
        for a, b in ((t, u), (t, v), (u, v)):
            assert np.allclose(np.einsum("ni,ni->n", a, b), 0.0, atol=1e-9)
        assert np.allclose(np.linalg.norm(t, axis=1), 1.0)
        moved += int(kept.sum())
        # A reset starts straight again.
        assert np.all(env.curvature[ended] == 0.0)
    assert moved > 1000


def test_a_held_aim_ramps_the_curvature_as_the_lattice_primitive_does_and_the_samples_see_the_rate():
    """The tip held at a full bend from straight: its curvature reaches kappa after kappa / (rate step)
    steps, its points are those of the lattice's primitive integrated independently, and finite
    differences of its samples (the metrics' own check) see a rate within the bound."""
    grid = synthetic_map((120, 120), seed=0, obstacle_fraction=0.0)
    env = make_env([grid], 1, _config(2, hard_starts=False, connect_goal=False), seed=0, auto_reset=False)
    env.set_kappa(0.02)
    env.set_rate(0.001)
    env.set_states([0], 0, [(10.0, 60.0)], [(110.0, 60.0)])
    full_left = int(np.flatnonzero((env.fractions == 1.0) & (env.axes[:, 0] > 0))[0])
    points = [env.frame[0, :3].copy()]
    for _ in range(24):
        env.step(np.array([full_left]))
        points.append(env.frame[0, :3].copy())
    assert np.isclose(np.linalg.norm(env.curvature[0]), 0.02)         # 0.02 / 0.001 = 20 mm: 20 steps of 1 mm
    # The same profile integrated here from the start state.
    state = np.zeros(12)
    entry_state(points[0], np.array([1.0, 0.0, 0.0]), True, state)
    knots = np.zeros((3, 3))
    primitive_knots(0.0, 0.0, 0.0, 0.02, 0.0, 0.001, 24 * env.step_mm, knots)
    out = np.zeros((200, 11))
    written = integrate_knots(state, knots, 3, 0.0, RAMP_SUB_MM, out)
    assert written > 0 and np.allclose(state[:3], points[-1], atol=1e-9)
    samples = np.vstack([out[i, :3] for i in range(written)] + [state[:3][None]])
    rates = curvature_rates(samples, from_straight=True)
    assert rates.max() <= 0.001 * 1.05 and menger_curvature(samples).max() <= 0.02 * (1 + 1e-6)


def test_the_state_dict_carries_the_curvature_and_a_restored_environment_steps_alike():
    env = make_env([_grid(3)], 16, _config(3), seed=2)
    for _ in _random_steps(env, 7, seed=3):
        pass
    state = env.state_dict()
    twin = make_env([_grid(3)], 16, _config(3), seed=9)
    twin.load_state_dict(state)
    assert np.array_equal(twin.vector, env.vector) and np.array_equal(twin.action_mask, env.action_mask)
    actions = env.action_mask.argmax(axis=1)
    env.step(actions)
    twin.step(actions)
    for name in ("frame", "curvature", "depth", "position", "reward"):
        assert np.array_equal(getattr(twin, name), getattr(env, name)), name


def test_a_rate_range_is_checked_and_belongs_to_steering():
    for bad in ((0.0, 0.01), (0.01, 0.001), (0.001, np.inf)):
        with pytest.raises(PlannerInputError, match="curvature_rate_range_per_mm2"):
            _config(2, curvature_rate_range_per_mm2=bad).resolved()
    with pytest.raises(PlannerInputError, match="steering option"):
        EnvConfig(ndim=2, curvature_rate_range_per_mm2=RATES).resolved()


@pytest.mark.parametrize("ndim", [2, 3])
def test_the_vector_holds_the_bend_features_where_the_network_reads_them_and_the_curvature_last(ndim):
    from CatheterRLPlannerLib.model.config import NetworkConfig
    from CatheterRLPlannerLib.model.network import ActorCritic

    config = _config(ndim, lookahead_steps=24).resolved()
    env = make_env([_grid(ndim)], 32, config, seed=4)
    for _ in _random_steps(env, 9, seed=2):
        pass
    network = ActorCritic(config, NetworkConfig(action_feature_head=True))
    at, count = network.bend_features_at, env.action_count
    assert at == config.bend_features_index
    look, aim = env.vector[:, at:at + count], env.vector[:, at + count:at + 2 * count]
    masked = ~env.action_mask
    assert np.all(look[masked] == 0.0) and np.all(aim[masked] == -1.0)
    assert np.all((look >= 0) & (look <= 1)) and np.all((aim >= -1) & (aim <= 1 + 1e-12))
    tail = env.vector[:, at + 2 * count:]
    assert tail.shape[1] == ndim + 1
    world = (env.curvature[:, :1] * env.frame[:, 6:9] + env.curvature[:, 1:] * env.frame[:, 9:12])[:, :ndim]
    np.testing.assert_allclose(tail[:, :ndim], world / env.kappa[:, None], atol=1e-12)
    np.testing.assert_allclose(tail[:, ndim], np.minimum(1.0, env.rate * env.step_mm / env.kappa))
