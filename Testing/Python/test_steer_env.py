"""The bounded-curvature steering MDP: kinematics, admissibility, reward, reproducibility."""

import json
import math

import numpy as np
import pytest
from scipy import ndimage

from CatheterRLPlannerLib.errors import PlannerInputError
from CatheterRLPlannerLib.trajectory import menger_curvature
from CatheterRLPlannerLib.rl import EnvConfig, make_env
from CatheterRLPlannerLib.anatomy.synthetic import synthetic_map
from CatheterRLPlannerLib.rl.steer_env import SteeringCatheterEnv, steering_actions

KAPPA = 0.1


def steer_config(ndim, **overrides):
    values = dict(ndim=ndim, action_space="steer", start_region="free", target_region="free",
                  kappa_max_per_mm=KAPPA, bend_levels=(0.5, 1.0))
    values.update(overrides)
    return EnvConfig(**values)


def empty_map(shape):
    return synthetic_map(shape, seed=0, obstacle_fraction=0.0)


def test_action_sets_and_sizes():
    fractions, axes = steering_actions(2, (0.5, 1.0))
    assert fractions.tolist() == [0.0, 0.5, 0.5, 1.0, 1.0] and axes[1:, 0].tolist() == [1, -1, 1, -1]
    fractions, axes = steering_actions(3, (0.25, 0.5, 1.0))
    assert len(fractions) == 19 == steer_config(3, bend_levels=(0.25, 0.5, 1.0)).action_count
    assert np.allclose(np.abs(axes[1:]).sum(axis=1), 1.0)
    config = steer_config(3)
    env = make_env([empty_map((24, 24, 24))], 3, config, seed=0)
    assert isinstance(env, SteeringCatheterEnv)
    assert env.vector.shape == (3, config.vector_size) and env.action_mask.shape == (3, config.action_count)


@pytest.mark.parametrize("ndim", [2, 3])
def test_holding_a_bend_follows_a_circle_of_the_bend_radius(ndim):
    shape = (80, 80) if ndim == 2 else (80, 80, 80)
    env = make_env([empty_map(shape)], 1, steer_config(ndim), seed=0, auto_reset=False)
    start = np.full(ndim, 40.0)
    start[0] = 5.0
    goal = start.copy()
    goal[0] = 75.0
    env.set_state(0, 0, start, goal)
    action = 3 if ndim == 2 else 9                  # full bend towards +j
    points = [env.position[0, :ndim].copy()]
    for _ in range(12):
        assert env.action_mask[0, action]
        env.step(np.array([action]))
        points.append(env.position[0, :ndim].copy())
        assert math.isclose(np.linalg.norm(env.heading[0]), 1.0, rel_tol=1e-9)
    points = np.asarray(points)
    steps = np.linalg.norm(np.diff(points, axis=0), axis=1)
    chord = 2.0 / KAPPA * math.sin(KAPPA * env.step_mm / 2.0)
    assert np.allclose(steps, chord, rtol=1e-9)
    points3 = np.zeros((len(points), 3))
    points3[:, :ndim] = points
    assert np.allclose(menger_curvature(points3), KAPPA, rtol=1e-6)
    # The bend turned the heading towards +j, staying in the i-j plane.
    assert env.heading[0, 1] > 0 and abs(env.heading[0, 2]) < 1e-12


def test_mask_is_the_clearance_of_the_arc(tmp_path):
    grid = synthetic_map((40, 40), seed=4, obstacle_fraction=0.2, catheter_radius_mm=0.6)
    config = steer_config(2)
    env = make_env([grid], 64, config, seed=1, auto_reset=False)
    fractions, axes = env.fractions, env.axes
    checked = 0
    for env_index in range(env.n_envs):
        position, heading = env.position[env_index, :2], env.heading[env_index, :2]
        for action in range(env.action_count):
            kappa = fractions[action] * KAPPA
            bend = axes[action, 0] * np.array([-heading[1], heading[0]])
            samples = []
            for arc in env.step_mm * np.arange(1, 5) / 4:
                if kappa > 0:
                    offset = heading * math.sin(kappa * arc) / kappa + bend * (1 - math.cos(kappa * arc)) / kappa
                else:
                    offset = heading * arc
                samples.append(position + offset)
            samples = np.asarray(samples)
            inside = np.all((samples >= 0) & (samples <= np.asarray(grid.shape) - 1))
            clearance = ndimage.map_coordinates(grid.clearance_mm, samples.T, order=1, mode="nearest")
            expected = bool(inside and clearance.min() >= grid.catheter_radius_mm)
            if env.action_mask[env_index].sum() > 1 or expected:
                assert env.action_mask[env_index, action] == expected
                checked += 1
    assert checked > 200


def test_reaching_the_target_and_failing():
    grid = empty_map((40, 40))
    env = make_env([grid], 2, steer_config(2), seed=0, auto_reset=False)
    env.set_state(0, 0, (10.0, 20.0), (11.5, 20.0))              # the next straight step passes the target
    env.set_state(1, 0, (0.5, 20.0), (30.0, 20.0), heading=(-1.0, 0.0))   # facing the grid's edge
    assert not env.action_mask[1, 1:].any()                       # no bend avoids the edge
    _, reward, terminated, truncated, info = env.step(np.array([0, 0]))
    assert terminated.tolist() == [True, False] and truncated.tolist() == [False, True]
    config = env.config
    assert reward[0] == pytest.approx(config.kw)
    distance_voxels = 30.0 - 0.5
    assert reward[1] == pytest.approx(-config.kw - (config.k2 * math.e + config.k_bend + config.kobst)
                                      * distance_voxels)
    assert info["episode_success"].tolist() == [True, False]
    # Without auto-reset an ended episode stays put.
    before = env.position.copy()
    env.step(np.array([0, 0]))
    assert np.array_equal(env.position, before)


def test_rollouts_never_exceed_the_curvature_limit():
    grid = synthetic_map((48, 48), seed=7, obstacle_fraction=0.12)
    env = make_env([grid], 32, steer_config(2), seed=5, auto_reset=False)
    rng = np.random.default_rng(0)
    trails = [env.position[:, :2].copy()]
    alive = np.ones(env.n_envs, bool)
    lengths = np.zeros(env.n_envs, int)
    for step in range(30):
        actions = (rng.random(env.action_mask.shape) * env.action_mask).argmax(axis=1)
        _, _, terminated, truncated, _ = env.step(actions)
        trails.append(env.position[:, :2].copy())
        lengths[alive] += 1
        alive &= ~(terminated | truncated)
    trails = np.stack(trails)
    checked = 0
    for env_index in range(env.n_envs):
        path = trails[:lengths[env_index] + 1, env_index]
        if len(path) >= 3:
            points = np.zeros((len(path), 3))
            points[:, :2] = path
            assert menger_curvature(points).max() <= KAPPA * (1 + 1e-6)
            checked += 1
    assert checked >= 10


def test_batch_members_match_single_environments_and_state_round_trips():
    grids = [synthetic_map((32, 32), seed=s) for s in (1, 2)]
    config = steer_config(2)
    batch = make_env(grids, 4, config, seed=[10, 11, 12, 13])
    single = make_env(grids, 1, config, seed=[12])
    rng = np.random.default_rng(3)
    for _ in range(40):
        actions = (rng.random(batch.action_mask.shape) * batch.action_mask).argmax(axis=1)
        batch.step(actions)
        single.step(actions[2:3])
        assert np.allclose(batch.position[2], single.position[0]) and np.allclose(batch.vector[2], single.vector[0])
    saved = batch.state_dict()
    copy = make_env(grids, 4, config, seed=0)
    copy.load_state_dict(saved)
    assert np.array_equal(copy.vector, batch.vector) and np.array_equal(copy.action_mask, batch.action_mask)
    actions = np.zeros(4, int)
    assert np.allclose(copy.step(actions)[1], batch.step(actions)[1])


def test_bad_steering_settings_are_refused():
    with pytest.raises(PlannerInputError, match="bend_levels"):
        steer_config(2, bend_levels=(0.5, 2.0)).resolved()
    with pytest.raises(PlannerInputError, match="action_space"):
        EnvConfig(action_space="teleport").resolved()
    with pytest.raises(PlannerInputError, match="egocentric"):
        SteeringCatheterEnv([empty_map((16, 16))], 1, steer_config(2, observation="frame"))
    env = make_env([empty_map((16, 16))], 1, steer_config(2), seed=0)
    with pytest.raises(PlannerInputError, match="heading"):
        env.set_state(0, 0, (4.0, 4.0), (4.0, 4.0))


def test_gymnasium_wrapper_runs_the_steering_action_space():
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env
    from CatheterRLPlannerLib.rl import gym_env

    grid = synthetic_map((24, 24), seed=2, obstacle_fraction=0.1)
    env = gym.make(gym_env.ENV_IDS[2], grids=[grid], action_space="steer", kappa_max_per_mm=KAPPA,
                   bend_levels=(0.5, 1.0), start_region="free", target_region="free", max_steps=30)
    check_env(env.unwrapped, skip_render_check=True)
    observation, _ = env.reset(seed=4)
    assert env.observation_space.contains(observation) and env.action_space.n == 5


@pytest.mark.parametrize("ndim", [2, 3])
def test_drawn_headings_lie_in_the_cone_and_follow_the_seed(ndim):
    env = make_env([empty_map((32,) * ndim)], 40, steer_config(ndim, heading_cone_deg=25.0), seed=0,
                   auto_reset=False)
    for index in range(env.n_envs):
        env.set_state(index, 0, (5.0,) * ndim, (25.0,) * ndim)
    env.draw_headings(range(1, env.n_envs), seed=3)
    towards = np.ones(ndim) / math.sqrt(ndim)
    angles = np.degrees(np.arccos(np.clip(env.heading[:, :ndim] @ towards, -1.0, 1.0)))
    assert angles[0] < 1e-4 and angles.max() <= 25.0 + 1e-6 and angles[1:].std() > 2.0
    first = env.heading.copy()
    env.draw_headings(range(1, env.n_envs), seed=3)
    assert np.array_equal(env.heading, first)


def test_the_shared_bend_scorer_reads_each_bend_by_its_own_features():
    import torch

    from CatheterRLPlannerLib.model.config import NetworkConfig
    from CatheterRLPlannerLib.model.network import ActorCritic

    config = steer_config(3).resolved()
    network = ActorCritic(config, NetworkConfig(action_feature_head=True))
    actions = config.action_count
    vector = torch.rand(4, config.vector_size)
    look = slice(config.vector_size - 2 * actions, config.vector_size - actions)
    aim = slice(config.vector_size - actions, config.vector_size)
    vector[:, look][:, 2] = vector[:, look][:, 5]
    vector[:, aim][:, 2] = vector[:, aim][:, 5]
    scores = network.with_bend_scores(torch.zeros(4, actions), vector)
    assert torch.allclose(scores[:, 2], scores[:, 5])               # same features, same score, any bend
    swapped = vector.clone()
    swapped[:, look] = vector[:, look].flip(1)
    swapped[:, aim] = vector[:, aim].flip(1)
    assert torch.allclose(network.with_bend_scores(torch.zeros(4, actions), swapped), scores.flip(1))
    plain = ActorCritic(config, NetworkConfig())
    assert plain.action_scorer is None and torch.equal(plain.with_bend_scores(scores, vector), scores)


@pytest.mark.parametrize("action_space,ndim", [("steer", 2), ("steer", 3), ("grid", 2), ("grid", 3)])
def test_equal_patch_keys_mean_equal_patches(action_space, ndim):
    # Planners compute each distinct patch's encoding once per plan, keyed by patch_keys().
    shape = (24, 24) if ndim == 2 else (16, 16, 16)
    grids = [synthetic_map(shape, seed=s) for s in (3, 4)]
    config = steer_config(ndim) if action_space == "steer" else EnvConfig(ndim=ndim, start_region="free",
                                                                           target_region="free")
    env = make_env(grids, 32, config, seed=7)
    rng = np.random.default_rng(0)
    patches, keys = [], []
    for _ in range(25):
        actions = (rng.random(env.action_mask.shape) * env.action_mask).argmax(axis=1)
        env.step(actions)
        patches.append(env.patch.copy())
        keys.append(env.patch_keys().copy())
    patches, keys = np.concatenate(patches), np.concatenate(keys)
    order = np.argsort(keys, kind="stable")
    same = keys[order][1:] == keys[order][:-1]
    assert same.sum() > 10                          # rollouts do share cells, or the cache is pointless
    first, second = order[:-1][same], order[1:][same]
    assert all(np.array_equal(patches[a], patches[b]) for a, b in zip(first, second))
    distinct = keys[order][1:] != keys[order][:-1]
    differing = [not np.array_equal(patches[a], patches[b])
                 for a, b in zip(order[:-1][distinct], order[1:][distinct])]
    assert np.mean(differing) > 0.5                 # and keys are not a constant


def test_largest_neighbour_step_is_the_largest_difference_between_touching_cells():
    from CatheterRLPlannerLib.space.gridgraph import largest_neighbour_step

    rng = np.random.default_rng(3)
    for shape in [(5, 6, 7), (6, 5, 1)]:
        values = rng.random(shape).astype(np.float32)
        padded = np.pad(values.astype(float), 1, constant_values=np.nan)
        expected = 0.0
        for offset in np.ndindex(3, 3, 3):
            steps = np.abs(padded[tuple(slice(o, o + n) for o, n in zip(offset, shape))] - values)
            if not np.isnan(steps).all():             # a flat array has no neighbours across its thin axis
                expected = max(expected, float(np.nanmax(steps)))
        assert largest_neighbour_step(values) == pytest.approx(expected, rel=1e-6)


@pytest.mark.parametrize("clearance_kind", ["distance", "random"])
def test_the_sure_free_shortcut_never_changes_a_free_check(clearance_kind):
    """_free_at skips the interpolation where the nearest cell's clearance proves the point free;
    on a distance map (where it fires) and on an arbitrary one (where the bound is loose), its
    answers are those of the full check at every point."""
    from CatheterRLPlannerLib.space.validity import clearance_at_index, point_free

    grid = synthetic_map((24, 24, 24), seed=5, obstacle_fraction=0.08)
    if clearance_kind == "random":
        grid.clearance_mm = np.random.default_rng(0).random(grid.shape).astype(np.float32) * 12.0
    env = make_env([grid], 1, steer_config(3), seed=0, auto_reset=False, regions=False)
    maps = env.maps
    ps = maps.padded_shape[0]
    clip, radius, sure_free = env.config.clearance_clip_mm, maps.catheter_radius_mm[0], maps.clearance_sure_free[0]
    points = np.random.default_rng(1).uniform(-1.0, 24.0, size=(20000, 3))
    shortcut = full = 0
    for x in points:
        fast = point_free(maps.occupancy, maps.clearance, 0, ps[0], ps[1], ps[2], maps.pad, 3, x[0], x[1], x[2], clip,
                        radius, sure_free)
        slow = point_free(maps.occupancy, maps.clearance, 0, ps[0], ps[1], ps[2], maps.pad, 3, x[0], x[1], x[2], clip,
                        radius, np.inf)
        interpolated = clearance_at_index(maps.clearance, 0, ps[0], ps[1], ps[2], maps.pad, 3, x[0], x[1], x[2], clip)
        assert fast == slow
        nearest = tuple(np.floor(x + 0.5).astype(int))
        inside = bool(np.all(x >= 0) and np.all(x <= 23))
        assert slow == (inside and interpolated >= radius and not grid.occupancy[nearest])
        if inside:
            shortcut += maps.clearance[np.ravel_multi_index(tuple(np.add(nearest, maps.pad)), tuple(ps))] >= sure_free
            full += 1
    if clearance_kind == "distance":
        assert shortcut > 0.3 * full            # the shortcut does fire on a distance map


@pytest.mark.parametrize("ndim", [2, 3])
def test_placing_environments_together_observes_as_placing_them_one_by_one(ndim):
    grid = synthetic_map((24,) * ndim, seed=2, obstacle_fraction=0.05)
    free = np.argwhere(grid.free)[::7][:12].astype(float)
    starts, targets = free[:6], free[6:12]
    together = make_env([grid], 6, steer_config(ndim), seed=0, auto_reset=False, regions=False)
    one_by_one = make_env([grid], 6, steer_config(ndim), seed=0, auto_reset=False, regions=False)
    together.set_states(range(6), 0, starts, targets)
    for env in range(6):
        one_by_one.set_state(env, 0, starts[env], targets[env])
    for name in ("position", "heading", "target", "patch", "vector", "action_mask"):
        assert np.array_equal(getattr(together, name), getattr(one_by_one, name)), name
    assert np.array_equal(together.patch_keys(), one_by_one.patch_keys())


def test_each_episode_draws_its_curvature_limit_and_observes_the_device():
    """kappa_range_per_mm: limits drawn log-uniformly per episode, every step's turn within its own
    episode's limit; observe_device: the vector carries the limit and the radius; checkpoints keep them."""
    from CatheterRLPlannerLib.rl.steer_env import DEVICE_RADIUS_SCALE_MM, DEVICE_TURN_SCALE

    grid = empty_map((48, 48)).with_catheter_radius(1.0)
    config = steer_config(2, kappa_range_per_mm=(0.005, 0.05), observe_device=True, heading_cone_deg=0.0)
    assert config.vector_size == steer_config(2).vector_size + 2
    env = make_env([grid], 256, config, seed=4)
    kappas = env.kappa.copy()
    assert kappas.min() >= 0.005 and kappas.max() <= 0.05
    # Log-uniform: about half of the draws below the geometric mean of the range.
    assert 0.4 < np.mean(kappas < math.sqrt(0.005 * 0.05)) < 0.6
    actions = env.fractions.shape[0]
    device = env.vector[:, 3 * 2 + 1 + actions:3 * 2 + 3 + actions]
    np.testing.assert_allclose(device[:, 0], kappas * env.step_mm / DEVICE_TURN_SCALE, rtol=1e-6)
    np.testing.assert_allclose(device[:, 1], 1.0 / DEVICE_RADIUS_SCALE_MM, rtol=1e-6)
    before = env.heading.copy()
    full_left = int(np.flatnonzero(env.fractions == 1.0)[0])
    env.step(np.where(env.action_mask[:, full_left], full_left, 0))
    turned = np.arccos(np.clip(np.einsum("na,na->n", before, env.heading), -1, 1))
    moved = ~(env.terminated | env.truncated)
    assert np.all(turned[moved] <= kappas[moved] * env.step_mm + 1e-9)
    took_full = moved & (env.previous_action == full_left)
    np.testing.assert_allclose(turned[took_full], kappas[took_full] * env.step_mm, rtol=1e-6)
    # A checkpoint restores each environment's limit and so its arcs.
    state = env.state_dict()
    other = make_env([grid], 256, config, seed=99)
    other.load_state_dict(state)
    np.testing.assert_array_equal(other.kappa, env.kappa)
    np.testing.assert_array_equal(other.arc_tables, env.arc_tables)
    # A planner sets the device's limit; a fixed-limit config draws none.
    env.set_kappa(0.02)
    assert np.all(env.kappa == 0.02)
    fixed = make_env([grid], 8, steer_config(2), seed=1)
    assert np.all(fixed.kappa == KAPPA)
    with pytest.raises(PlannerInputError, match="kappa_range_per_mm"):
        steer_config(2, kappa_range_per_mm=(0.05, 0.01)).resolved()


def _starts_that_connect(env, grid):
    """Which environments' one arc from the start to the target is within the limit and clear, by
    the planner's own check (space.curves), not the environment's kernel."""
    from CatheterRLPlannerLib.space.curves import CurveChecker, arc_to_point, pack_pieces

    checker = CurveChecker(grid)
    spacing = np.ones(3)
    spacing[:grid.ndim] = grid.spacing_mm
    starts, targets = env.position * spacing, env.target * spacing
    arcs = arc_to_point(starts, env.heading, targets)
    within = arcs["ok"] & (arcs["kappa"] <= env.kappa * (1 + 1e-9))
    pieces = pack_pieces(starts, env.heading, arcs["bend"], arcs["kappa"], arcs["length"])
    connects = np.zeros(env.n_envs, bool)
    connects[within] = checker.valid_each(pieces[within][:, None, :], np.ones(int(within.sum()), np.int64))
    return connects


def _kernel_connects(env):
    """The environment's own goal-connection rule (its success test) at each start."""
    from CatheterRLPlannerLib.rl.steer_env import _connects

    maps = env.maps
    return np.array([_connects(env.ndim, *env.position[e], *env.heading[e], env.target[e], *maps.spacing[m], env.kappa[e],
                               maps.occupancy, maps.clearance, maps.offsets[m], *maps.padded_shape[m], maps.pad,
                               env.config.clearance_clip_mm, maps.catheter_radius_mm[m], maps.clearance_sure_free[m])
                     for e, m in enumerate(env.map_id.tolist())])


@pytest.mark.parametrize("ndim", [2, 3])
def test_hard_starts_never_begin_where_the_goal_connection_already_succeeds(ndim):
    """hard_starts: an episode whose one arc from the start already reaches the target (the arc the
    planner tries before the policy's first step) is drawn again, at reset and at every auto-reset;
    without it a fair share of episodes begin so."""
    grid = synthetic_map((40,) * ndim, seed=5, obstacle_fraction=0.1).with_catheter_radius(0.5)
    base = dict(kappa_range_per_mm=(0.005, 0.05), observe_device=True, connect_goal=True)
    easy = make_env([grid], 256, steer_config(ndim, **base), seed=3)
    assert _starts_that_connect(easy, grid).mean() > 0.05
    hard = make_env([grid], 256, steer_config(ndim, hard_starts=True, **base), seed=3)
    # None by the environment's own rule; by the planner's (samples every 0.5 mm, not every quarter
    # voxel) an arc grazing the margin may differ (measured: 1 of 256 in 2D).
    assert not _kernel_connects(hard).any()
    assert _starts_that_connect(hard, grid).mean() <= 0.02
    rng = np.random.default_rng(0)
    restarted = 0
    for _ in range(6):
        _, _, terminated, truncated, _ = hard.step(rng.integers(0, hard.action_count, hard.n_envs))
        ended = terminated | truncated
        restarted += int(ended.sum())
        assert not _kernel_connects(hard)[ended].any()
    assert restarted > 0
    with pytest.raises(PlannerInputError, match="needs connect_goal"):
        steer_config(ndim, hard_starts=True).resolved()


def test_training_maps_at_several_diameters():
    from CatheterRLPlannerLib.training.config import TrainConfig
    from CatheterRLPlannerLib.training.maps import describe_maps, training_maps

    config = TrainConfig(map_source="synthetic", synthetic_maps=2, catheter_diameters_mm=(1.0, 3.0),
                         env=steer_config(2, observe_device=True))
    maps = training_maps(config)
    assert [grid.catheter_radius_mm for grid in maps] == [0.5, 1.5, 0.5, 1.5]
    assert [row["catheter_diameter_mm"] for row in describe_maps(config)] == [1.0, 3.0, 1.0, 3.0]
    assert TrainConfig.from_dict(json.loads(json.dumps(config.to_dict()))) == config
    with pytest.raises(PlannerInputError, match="catheter_diameters_mm"):
        TrainConfig(map_source="synthetic", catheter_diameters_mm=(0.0,)).validate()


def test_connect_goal_ends_an_episode_where_one_arc_within_the_limit_reaches_the_target():
    grid = empty_map((48, 48))
    vessels = np.zeros((48, 48), bool)
    vessels[22:26, 18:22] = True                     # on the straight line from (5, 10) to (40, 30)
    from test_ga3c_planner import vessel_grid_2d

    blocked = vessel_grid_2d(vessels, 0.0)
    results = {}
    for name, map_, connect in (("open", grid, True), ("open, off", grid, False), ("blocked", blocked, True)):
        config = steer_config(2, kappa_max_per_mm=0.05, heading_cone_deg=0.0, connect_goal=connect)
        env = make_env([map_], 2, config, seed=0, auto_reset=False, regions=False)
        env.set_states(range(2), 0, [[5, 10]] * 2, [[40, 30]] * 2)
        _, reward, terminated, _, _ = env.step(np.zeros(2, np.int64))
        results[name] = (bool(terminated[0]), float(reward[0]))
    assert results["open"] == (True, config.kw)
    assert not results["open, off"][0] and not results["blocked"][0]
