"""Control-affine systems (thesis 4.1-4.2); importing this package registers every one with gymnasium.

Every module of the package is imported (`import_submodules`); each system class registers itself with
`register_system`, into `SYSTEMS` (name -> class) and into gymnasium's registry (`cls.gym_id`, with
`cls.max_episode_steps`): "mountain_car" as "safelearn/MountainCar-v0" (999 steps), "pendulum" as
"safelearn/Pendulum-v0" (200 steps), "cartpole" as "safelearn/CartPole-v0" and "quadrotor2d" as
"safelearn/Quadrotor2D-v0" (250 steps each). A new system is one new module here plus its conf/env YAML.
"""

from __future__ import annotations

from safelearn.envs.base import ControlAffineEnv, Transition
from safelearn.envs.cartpole import CartPoleEnv
from safelearn.envs.mountain_car import MountainCarEnv
from safelearn.envs.pendulum import PendulumEnv
from safelearn.envs.quadrotor2d import Quadrotor2DEnv
from safelearn.envs.registry import SYSTEMS, import_submodules, register_system, unregister_system

__all__ = [
    "SYSTEMS",
    "CartPoleEnv",
    "ControlAffineEnv",
    "MountainCarEnv",
    "PendulumEnv",
    "Quadrotor2DEnv",
    "Transition",
    "register_system",
    "unregister_system",
]

import_submodules(__name__)
