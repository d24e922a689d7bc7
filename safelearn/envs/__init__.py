"""Control-affine environments (thesis 4.1-4.2); importing this package registers them with gymnasium.

Registered ids: "safelearn/MountainCar-v0" (999 steps) and "safelearn/Pendulum-v0" (200 steps).
`ENVS` maps a short name to the class, for configs and for the contract tests.
"""

from __future__ import annotations

import gymnasium

from safelearn.envs.base import ControlAffineEnv, Transition
from safelearn.envs.mountain_car import MountainCarEnv
from safelearn.envs.pendulum import PendulumEnv

__all__ = ["ENVS", "GYM_IDS", "ControlAffineEnv", "MountainCarEnv", "PendulumEnv", "Transition"]

ENVS: dict[str, type[ControlAffineEnv]] = {"mountain_car": MountainCarEnv, "pendulum": PendulumEnv}

# gymnasium id -> (entry point, max_episode_steps)
GYM_IDS: dict[str, tuple[str, int]] = {
    "safelearn/MountainCar-v0": (
        "safelearn.envs.mountain_car:MountainCarEnv",
        MountainCarEnv.max_episode_steps,
    ),
    "safelearn/Pendulum-v0": ("safelearn.envs.pendulum:PendulumEnv", PendulumEnv.max_episode_steps),
}

for _env_id, (_entry_point, _max_steps) in GYM_IDS.items():
    if _env_id not in gymnasium.registry:  # guard against double registration (reloads)
        gymnasium.register(id=_env_id, entry_point=_entry_point, max_episode_steps=_max_steps)
