"""Every registered system fulfils the contract of tests/envs/contract.py, and so does a system defined here.

The slope system below is the plug-in claim in miniature: a module-level ControlAffineEnv subclass with
`register_system` is all it takes for gymnasium.make, `SYSTEMS` and the full contract.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence

import gymnasium
import numpy as np
import pytest
import torch
from torch import Tensor

from safelearn.barriers import HalfSpaceBarrier
from safelearn.ecbf import ecbf_invariant, true_cbc
from safelearn.envs import SYSTEMS, ControlAffineEnv, register_system, unregister_system
from safelearn.envs.base import check_finite, check_nonnegative, check_positive

from .contract import CONTRACT, System

GRAVITY = 9.81


class SlopeEnv(ControlAffineEnv):
    """Damped double integrator on a slope with a wall: x = (q, v), q̇ = v, v̇ = -c v - g sin φ + u.

    The wall at q = wall is a HalfSpaceBarrier h = wall - q of relative degree 2; the reward asks for q = 0.
    """

    def __init__(
        self,
        damping: float = 0.5,
        slope: float = 0.2,
        wall: float = 1.0,
        u_max: float = 3.0,
        dt: float = 0.05,
        k_alpha: Sequence[float] = (1.0, 2.0),
        integrator: str = "euler",
        terminate_unsafe: bool = True,
        start_q: Sequence[float] = (-0.5, 0.0),
        start_v: Sequence[float] = (-0.2, 0.2),
        render_mode: str | None = None,
    ) -> None:
        self.damping = check_nonnegative("damping", damping)
        self.slope = check_finite("slope", slope)
        self.u_max = check_positive("u_max", u_max)
        super().__init__(
            n=2,
            m=1,
            dt=dt,
            action_low=np.array([-self.u_max]),
            action_high=np.array([self.u_max]),
            barriers=HalfSpaceBarrier(
                normal=(-1.0, 0.0), offset=-check_finite("wall", wall), k_alpha=k_alpha
            ),
            integrator=integrator,
            start={"start_q": start_q, "start_v": start_v},
            positions=(0,),
            velocities=(1,),
            terminate_unsafe=terminate_unsafe,
            render_mode=render_mode,
        )

    def drift(self, x: Tensor) -> Tensor:
        return torch.stack((x[..., 1], -self.damping * x[..., 1] - GRAVITY * math.sin(self.slope)), dim=-1)

    def gain(self, x: Tensor) -> Tensor:
        zero = torch.zeros_like(x[..., 0])
        return torch.stack((zero, zero + 1.0), dim=-1).unsqueeze(-1)

    def reward(self, x: Tensor, u: Tensor, x_next: Tensor) -> Tensor:
        return -(x_next[..., 0] ** 2) - 0.01 * (u**2).sum(-1)


@pytest.fixture(scope="module")
def slope() -> Iterator[System]:
    """SlopeEnv registered for the duration of this module (other modules see only the package's systems)."""
    cls = register_system("slope", gym_id="safelearn-test/Slope-v0", max_episode_steps=300)(SlopeEnv)
    try:
        yield cls
    finally:
        unregister_system("slope")


def check_id(check: Callable) -> str:
    return check.__name__.removeprefix("check_")


def test_the_package_registers_its_systems() -> None:
    assert {"mountain_car", "pendulum"} <= set(SYSTEMS)
    for name, cls in SYSTEMS.items():
        assert cls.system_name == name and cls.gym_id in gymnasium.registry


@pytest.mark.parametrize("check", CONTRACT, ids=check_id)
@pytest.mark.parametrize("name", sorted(SYSTEMS))
def test_registered_system_fulfils_the_contract(name: str, check: Callable[[System], None]) -> None:
    check(SYSTEMS[name])


@pytest.mark.parametrize("check", CONTRACT, ids=check_id)
def test_a_system_defined_in_a_test_module_fulfils_the_contract(
    slope: System, check: Callable[[System], None]
) -> None:
    check(slope)


def test_the_system_defined_here_is_registered_and_made(slope: System) -> None:
    assert SYSTEMS["slope"] is SlopeEnv and SlopeEnv.gym_id == "safelearn-test/Slope-v0"
    env = gymnasium.make("safelearn-test/Slope-v0", wall=0.5)
    assert isinstance(env.unwrapped, SlopeEnv) and env.unwrapped.barriers[0].offset == -0.5
    obs, _ = env.reset(seed=0)
    steps = 0
    while True:  # push up the slope into the wall: the episode ends there (terminate_unsafe)
        obs, _, terminated, truncated, info = env.step(np.array([3.0]))
        steps += 1
        if terminated or truncated:
            break
    assert terminated and not info["safe"] and obs[0] > 0.5 and steps < 300


def test_the_system_defined_here_has_the_expected_cbc(slope: System) -> None:
    """CBC⁽²⁾ of h = wall - q by hand: ḧ + 2ḣ + h = (c v + g sin φ - u) - 2v + (wall - q)."""
    env = slope()
    x = torch.tensor([[0.2, 0.5], [0.9, -0.3], [1.2, 0.1]], dtype=torch.float64)
    u = torch.tensor([[1.0], [-2.0], [0.5]], dtype=torch.float64)
    q, v = x[:, 0], x[:, 1]
    expected = 0.5 * v + GRAVITY * math.sin(0.2) - u[:, 0] - 2 * v + (1.0 - q)
    torch.testing.assert_close(
        true_cbc(env.barriers[0], env.drift, env.gain, x, u), expected, rtol=1e-12, atol=1e-14
    )
    check = ecbf_invariant(env.barriers[0], env.drift, x)  # poles (1, 1): inside iff h >= 0 and -v + h >= 0
    assert check.inside.tolist() == [True, True, False]
    torch.testing.assert_close(check.margins[:, 1], -v + (1.0 - q), rtol=0, atol=1e-15)
