"""The batched MDP environment: reward terms by hand, masks, termination, determinism, gymnasium."""

import math

import numpy as np
import pytest

from CatheterRLPlannerLib.anatomy.grid import assemble_grid
from CatheterRLPlannerLib.space.gridgraph import neighbour_offsets
from CatheterRLPlannerLib.rl import BatchedCatheterEnv, EnvConfig, reward_terms

MOVES2 = [tuple(m) for m in neighbour_offsets(2)]
MOVES3 = [tuple(m) for m in neighbour_offsets(3)]


def open_grid(shape, obstacles=(), radius=0.0, target_cells=(), entry_cells=()):
    ndim = len(shape)
    vessels = np.zeros(shape, bool)
    for cell in obstacles:
        vessels[cell] = True
    matrix = np.zeros((4, ndim + 1))
    matrix[:ndim, :ndim] = np.eye(ndim)
    matrix[3, ndim] = 1.0
    target = np.zeros(shape, bool)
    for cell in target_cells:
        target[cell] = True
    grid = assemble_grid({"outside_brain": np.zeros(shape, bool), "vessels": vessels}, target if target_cells else None,
                         matrix, radius, {}, entry_min_height_mm=None)
    if entry_cells:
        grid.masks["entry"] = np.zeros(shape, bool)
        for cell in entry_cells:
            grid.masks["entry"][cell] = True
    return grid


def env_for(grid, **overrides):
    config = EnvConfig(ndim=grid.ndim, start_region="free", target_region="free", **overrides)
    return BatchedCatheterEnv([grid], 1, config, seed=0)


def step_one(env, move, moves):
    _, reward, terminated, truncated, info = env.step(np.array([moves.index(move)]))
    return float(reward[0]), bool(terminated[0]), bool(truncated[0])


def test_reward_terms_by_hand_2d():
    grid = open_grid((20, 20), obstacles=[(8, 9)])
    env = env_for(grid)
    env.set_state(0, 0, (5, 5), (10, 5))
    # Move +R from (5,5) toward (10,5): D = 4 voxels, alpha = 0, first move so beta = 0, far from obstacles.
    reward, terminated, _ = step_one(env, (1, 0), MOVES2)
    assert reward == pytest.approx(-4 / 32 - 0.2 * math.exp(0.0))
    assert not terminated
    # Diagonal from (6,5) to (7,6): D = sqrt(10), alpha = beta = pi/4, 3.2 voxels from the obstacle.
    reward, _, _ = step_one(env, (1, 1), MOVES2)
    assert reward == pytest.approx(-math.sqrt(10) / 32 - 0.2 * math.exp(0.25) - 0.5 * 0.5)
    # From (8,7) to (8,8), one voxel from the obstacle at (8,9): kobst applies.
    env.set_state(0, 0, (8, 7), (10, 5), previous_action=MOVES2.index((1, 1)))
    reward, _, _ = step_one(env, (0, 1), MOVES2)                  # to (8,8), 1 voxel from (8,9)
    alpha = math.acos(np.dot((0, 1), (2, -2)) / (1 * math.sqrt(8)))   # 135 degrees
    beta = math.pi / 4
    distance = math.sqrt(2 ** 2 + 3 ** 2)
    assert reward == pytest.approx(-distance / 32 - 0.2 * math.exp(alpha / math.pi) - 0.5 * beta / (math.pi / 2) - 0.5)


def test_reaching_the_target_pays_kw_and_terminates():
    grid = open_grid((10, 10))
    env = env_for(grid)
    env.set_state(0, 0, (4, 4), (5, 5))
    reward, terminated, truncated = step_one(env, (1, 1), MOVES2)
    assert reward == 6.0 and terminated and not truncated
    assert env.final_success[0] and env.final_length[0] == 1 and env.final_return[0] == 6.0


def test_alpha_and_beta_in_3d():
    grid = open_grid((12, 12, 12))
    env = env_for(grid)
    env.set_state(0, 0, (2, 2, 2), (9, 2, 2), previous_action=MOVES3.index((-1, 0, 0)))
    reward, _, _ = step_one(env, (1, 1, 1), MOVES3)
    alpha = math.acos(1 / math.sqrt(3))              # (1,1,1) vs +R
    beta = math.acos(-1 / math.sqrt(3))              # (1,1,1) vs -R
    distance = math.sqrt(6 ** 2 + 1 + 1)
    assert reward == pytest.approx(-distance / 32 - 0.2 * math.exp(alpha / math.pi) - 0.5 * beta / (math.pi / 2))
    terms = reward_terms((2, 2, 2), (3, 3, 3), (9, 2, 2), (-1, 0, 0), (1, 1, 1), 100.0, 0.0, EnvConfig(ndim=3))
    assert terms["alpha_rad"] == pytest.approx(alpha) and terms["beta_rad"] == pytest.approx(beta)
    assert terms["total"] == pytest.approx(reward)


def test_kobst_uses_the_catheter_surface():
    # With a 1.25 mm catheter radius, free cells are >= 1.414 mm from obstacles; kobst applies within
    # 1 voxel of the catheter's surface, i.e. clearance <= 2.25 mm.
    grid = open_grid((15, 15), obstacles=[(7, 10)], radius=1.25)
    env = env_for(grid)
    env.set_state(0, 0, (7, 6), (7, 2))
    reward_far, _, _ = step_one(env, (1, 0), MOVES2)      # (8,6): clearance sqrt(1+16) = 4.12
    env.set_state(0, 0, (6, 7), (7, 2))
    reward_near, _, _ = step_one(env, (1, 1), MOVES2)     # (7,8): clearance 2.0 -> kobst
    expected_near = reward_terms((6, 7), (7, 8), (7, 2), None, (1, 1), 2.0, 1.25, EnvConfig())
    assert expected_near["obstacle"] == -0.5
    assert reward_near == pytest.approx(expected_near["total"])
    assert reward_far == pytest.approx(reward_terms((7, 6), (8, 6), (7, 2), None, (1, 1), math.sqrt(17), 1.25,
                                                    EnvConfig())["total"])


def test_masks_and_inadmissible_moves():
    grid = open_grid((6, 6), obstacles=[(3, 3)])
    env = env_for(grid)
    env.set_state(0, 0, (0, 2), (5, 5))
    mask = env.action_mask[0]
    for index, (di, dj) in enumerate(MOVES2):
        cell = (0 + di, 2 + dj)
        expected = 0 <= cell[0] < 6 and 0 <= cell[1] < 6 and cell != (3, 3)
        assert mask[index] == expected, (di, dj)
    reward, terminated, _ = step_one(env, (-1, 0), MOVES2)       # out of the grid
    assert reward == -1.0 and not terminated
    agent, _ = env.cells()
    assert tuple(agent[0]) == (0, 2), "an inadmissible move leaves the agent in place"
    env.set_state(0, 0, (2, 2), (5, 5))
    assert not env.action_mask[0][MOVES2.index((1, 1))]
    step_one(env, (1, 1), MOVES2)
    assert tuple(env.cells()[0][0]) == (2, 2)


@pytest.mark.parametrize("ndim", [2, 3])
def test_diagonal_moves_never_squeeze_between_obstacle_cells(ndim):
    """The box rule: a diagonal move is admissible only when every cell of its box is free."""
    from itertools import product

    shape = (5,) * ndim
    centre = (2,) * ndim
    moves = MOVES2 if ndim == 2 else MOVES3
    rng = np.random.default_rng(ndim)
    for _ in range(30):
        others = [c for c in product(range(1, 4), repeat=ndim) if c != centre]
        blocked = [others[i] for i in rng.choice(len(others), rng.integers(1, 4), replace=False)]
        env = env_for(open_grid(shape, obstacles=blocked))
        env.set_state(0, 0, centre, (0,) * ndim if (0,) * ndim not in blocked else (4,) * ndim)
        for index, move in enumerate(moves):
            box = [tuple(c + m * b for c, m, b in zip(centre, move, bits))
                   for bits in product((0, 1), repeat=ndim) if any(bits)]
            assert env.action_mask[0][index] == all(cell not in blocked for cell in box), (blocked, move)
    # Two obstacle cells touching at a corner: the diagonal between them is closed both ways.
    grid = open_grid((4, 4), obstacles=[(1, 2), (2, 1)])
    env = env_for(grid)
    env.set_state(0, 0, (1, 1), (3, 3))
    assert not env.action_mask[0][MOVES2.index((1, 1))]
    reward, _, _ = step_one(env, (1, 1), MOVES2)
    assert reward == -1.0 and tuple(env.cells()[0][0]) == (1, 1)


def test_truncation_after_max_steps():
    grid = open_grid((20, 20))
    env = env_for(grid, max_steps=3)
    env.set_state(0, 0, (1, 1), (18, 18))
    flags = [step_one(env, (0, 1), MOVES2)[1:] for _ in range(3)]
    assert flags == [(False, False), (False, False), (False, True)]
    assert env.final_length[0] == 3 and not env.final_success[0]


def random_admissible(mask, rng):
    return (rng.random(mask.shape) * mask).argmax(axis=1)


@pytest.mark.parametrize("ndim, observation", [(2, "egocentric"), (2, "frame"), (3, "egocentric"), (3, "frame")])
def test_batched_and_single_agree_step_for_step(ndim, observation):
    from CatheterRLPlannerLib.rl.gym_env import CatheterEnv
    shape = (24, 20) if ndim == 2 else (14, 12, 10)
    rng = np.random.default_rng(0)
    obstacles = [tuple(c) for c in rng.integers(0, shape, size=(20, ndim))]
    grid_a = open_grid(shape, obstacles=obstacles)
    grid_b = open_grid(shape, obstacles=obstacles[:5])
    config = EnvConfig(ndim=ndim, observation=observation, start_region="free", target_region="free", max_steps=25,
                       frame_size=8 if ndim == 3 else 16, patch_radius=3)
    seeds = [11, 12, 13]
    batched = BatchedCatheterEnv([grid_a, grid_b], 3, config, seed=seeds)
    singles = [CatheterEnv([grid_a, grid_b], config) for _ in seeds]
    observations = [env.reset(seed=seed)[0] for env, seed in zip(singles, seeds)]
    for env_index, observation_single in enumerate(observations):
        np.testing.assert_array_equal(observation_single["patch"], batched.patch[env_index])
    dones = 0
    for _ in range(120):
        actions = random_admissible(batched.action_mask, rng)
        _, rewards, terminated, truncated, _ = batched.step(actions)
        for env_index, env in enumerate(singles):
            observation, reward, term, trunc, _ = env.step(actions[env_index])
            assert reward == rewards[env_index] and term == terminated[env_index] and trunc == truncated[env_index]
            if term or trunc:
                dones += 1
                observation, _ = env.reset()
            np.testing.assert_array_equal(observation["patch"], batched.patch[env_index])
            np.testing.assert_array_equal(observation["vector"], batched.vector[env_index])
            np.testing.assert_array_equal(observation["action_mask"], batched.action_mask[env_index])
    assert dones > 5
    assert len(set(batched.map_id.tolist())) >= 1


def test_same_seed_same_episodes_and_maps_vary():
    grids = [open_grid((16, 16)), open_grid((16, 16), obstacles=[(4, 4)]), open_grid((12, 18))]
    config = EnvConfig(ndim=2, start_region="free", target_region="free", max_steps=1)
    a = BatchedCatheterEnv(grids, 64, config, seed=5)
    b = BatchedCatheterEnv(grids, 64, config, seed=5)
    c = BatchedCatheterEnv(grids, 64, config, seed=6)
    np.testing.assert_array_equal(a.position, b.position)
    np.testing.assert_array_equal(a.target, b.target)
    assert not np.array_equal(a.position, c.position)
    assert set(a.map_id.tolist()) == {0, 1, 2}
    for _ in range(5):
        actions = random_admissible(a.action_mask, np.random.default_rng(0))
        a.step(actions)
        b.step(actions)
    np.testing.assert_array_equal(a.patch, b.patch)


def test_egocentric_patch_and_frame_content():
    grid = open_grid((20, 20), obstacles=[(11, 10)], target_cells=[(14, 10)], entry_cells=[(8, 10)])
    env = BatchedCatheterEnv([grid], 1, EnvConfig(ndim=2, patch_radius=3, max_steps=50), seed=0)
    agent, target = env.cells()
    assert tuple(agent[0]) == (8, 10) and tuple(target[0]) == (14, 10)
    patch = env.patch[0]
    assert patch.shape == (3, 7, 7)
    assert patch[0, 3 + 3, 3] == 1.0 and patch[0].sum() == 1.0             # the obstacle 3 cells along +i
    assert patch[2].sum() == 0.0                                            # the target is 6 cells away
    np.testing.assert_allclose(patch[1, 3, 3], 3.0 / 10.0)
    np.testing.assert_allclose(env.vector[0, :3], [1.0, 0.0, 0.06])
    env.set_state(0, 0, (12, 12), (14, 10))
    assert env.patch[0, 2, 3 + 2, 3 - 2] == 1.0 and env.patch[0, 2].sum() == 1.0
    frame_env = BatchedCatheterEnv([grid], 1, EnvConfig(ndim=2, observation="frame", frame_size=10), seed=0)
    frame = frame_env.patch[0]
    assert frame.shape == (3, 10, 10)
    assert frame[0, 5, 5] == 1.0 and frame[0].sum() == 1.0
    assert frame[1, 4, 5] == 1.0 and frame[1].sum() == 1.0 and frame[2, 7, 5] == 1.0 and frame[2].sum() == 1.0


@pytest.mark.parametrize("ndim", [2, 3])
def test_gymnasium_check_env_and_registration(ndim):
    import gymnasium as gym
    from gymnasium.utils.env_checker import check_env
    from CatheterRLPlannerLib.rl import gym_env
    shape = (20, 18) if ndim == 2 else (10, 10, 9)
    grid = open_grid(shape, obstacles=[(5,) * ndim])
    env = gym.make(gym_env.ENV_IDS[ndim], grids=[grid], start_region="free", target_region="free", max_steps=30)
    check_env(env.unwrapped, skip_render_check=True)
    observation, _ = env.reset(seed=3)
    assert env.observation_space.contains(observation)


@pytest.mark.parametrize("seed", range(3))
def test_the_frame_pools_the_map_as_a_cell_by_cell_maximum_would(seed):
    """The global frame is a max-pool into ``size`` bins per axis (cell c of n in bin c * size // n):
    checked against a scatter of every cell, for maps larger and smaller than the frame."""
    from CatheterRLPlannerLib.rl.env_base import _downsample_max

    rng = np.random.default_rng(seed)
    for _ in range(40):
        shape = tuple(int(v) for v in rng.integers(1, 45, rng.integers(2, 4)))
        size = int(rng.integers(1, 50))
        occupancy = rng.random(shape) < rng.uniform(0.01, 0.5)
        expected = np.zeros((size,) * len(shape), np.float32)
        for cell in np.argwhere(occupancy):
            expected[tuple(int(c) * size // n for c, n in zip(cell, shape))] = 1.0
        pooled = _downsample_max(occupancy, size)
        assert pooled.dtype == np.float32
        np.testing.assert_array_equal(pooled, expected)
