"""Reinforcement learning: the paper's MDP as a batched environment and gymnasium environments.

Importing this package registers ``CatheterRLPlanner/Catheter2D-v0`` and ``CatheterRLPlanner/Catheter3D-v0``
with gymnasium; ``gym.make("CatheterRLPlannerLib.rl:CatheterRLPlanner/Catheter2D-v0")`` imports it for you.
"""

from .env import BatchedCatheterEnv, EnvConfig, reward_terms
from .gym_env import ENV_IDS, CatheterEnv, register_envs

__all__ = ["ENV_IDS", "BatchedCatheterEnv", "CatheterEnv", "EnvConfig", "register_envs", "reward_terms"]
