"""RL environments: the paper's MDP and the steering MDP as batched environments, and gymnasium wrappers.

Importing this package registers ``CatheterRLPlanner/Catheter2D-v0`` and ``CatheterRLPlanner/Catheter3D-v0``
with gymnasium; ``gym.make("CatheterRLPlannerLib.rl:CatheterRLPlanner/Catheter2D-v0")`` imports it for you.
"""

from .env_base import EnvConfig
from .environments import make_env
from .grid_env import BatchedCatheterEnv, reward_terms
from .gym_env import ENV_IDS, CatheterEnv, register_envs
from .steer_env import SteeringCatheterEnv

__all__ = ["ENV_IDS", "BatchedCatheterEnv", "CatheterEnv", "EnvConfig", "SteeringCatheterEnv", "make_env",
           "register_envs", "reward_terms"]
