"""Inverted pendulum, thesis (4.4)-(4.6).

Dynamics (4.4), x = (θ, ω), θ = 0 hanging down (thesis convention; Gym's Pendulum has θ = 0 upright),
u ∈ [-u_max, u_max] a torque:

    θ̇ = ω,    ω̇ = -(g/l) sin θ + u/(m l²),    i.e.  f = [ω, -(g/l) sin θ],  g = [0, 1/(m l²)].

Defaults g = 10, m = l = 1, u_max = 7.5, dt = 0.05 (Gym's Pendulum step). No state limits and no angle
wrapping: the episode ends when |θ - θ_ref| > cone (θ_ref = π upright, cone = 3π/4 keeps θ in [π/4, 7π/4]),
and, by default, when the state becomes unsafe.

Integrators: "euler" (default) x' = x + dt·F(x)ū, so (x' - x)/dt = F(x)ū exactly; "semi_implicit" is Gym's
order (ω first, then θ += dt·ω'). The GP targets are the forward finite differences info["xdot"] =
(x' - x)/dt of consecutive states (thesis 3.5).

Barrier (4.5): h(x) = cos(Δθ) - cos(θ - θ_unsafe), θ_unsafe = π/4, Δθ = π/8 (unsafe sector
|θ - π/4| < π/8), relative degree 2, k_alpha = (4, 4) by default (double pole at -2).
Reward (4.6) of a step into x': ε_1 exp(-ε_2 (θ' - θ_ref)²), ε_1 = 5, ε_2 = 1.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from safelearn.barriers import AngularSectorBarrier
from safelearn.envs.base import ControlAffineEnv, check_finite, check_positive
from safelearn.envs.registry import register_system
from safelearn.errors import ArgumentError


@register_system("pendulum", gym_id="safelearn/Pendulum-v0", max_episode_steps=200)  # as Gym's Pendulum-v1
class PendulumEnv(ControlAffineEnv):
    """Inverted pendulum (4.4)-(4.6) as a control-affine gymnasium environment (n = 2, m = 1).

    The physical constants are named gravity, mass, length (the thesis's g, m, l) because `gain` and `m`
    (the action dimension) are taken by the interface.

    Args:
        gravity: g > 0.
        mass: m > 0.
        length: l > 0.
        u_max: torque bound, u ∈ [-u_max, u_max].
        dt: integration step (> 0).
        theta_unsafe: centre θ_unsafe of the unsafe sector (4.5).
        delta_theta: half-width Δθ ∈ (0, π) of the unsafe sector.
        eps1: reward scale ε_1 > 0 (4.6).
        eps2: reward width ε_2 > 0 (4.6).
        theta_ref: reference angle θ_ref (π: upright).
        cone: the episode ends when |θ - θ_ref| > cone, cone ∈ (0, π].
        terminate_unsafe: also terminate when h(x') < 0.
        k_alpha: ECBF gains (k_1, k_2).
        integrator: "euler" or "semi_implicit".
        start_theta: θ ~ U(low, high) at reset (inside the cone).
        start_omega: ω ~ U(low, high) at reset.
        render_mode: must be None (no rendering).
    """

    def __init__(
        self,
        gravity: float = 10.0,
        mass: float = 1.0,
        length: float = 1.0,
        u_max: float = 7.5,
        dt: float = 0.05,
        theta_unsafe: float = math.pi / 4,
        delta_theta: float = math.pi / 8,
        eps1: float = 5.0,
        eps2: float = 1.0,
        theta_ref: float = math.pi,
        cone: float = 3 * math.pi / 4,
        terminate_unsafe: bool = True,
        k_alpha: Sequence[float] = (4.0, 4.0),
        integrator: str = "euler",
        start_theta: Sequence[float] = (math.pi - 0.3, math.pi + 0.3),
        start_omega: Sequence[float] = (-0.3, 0.3),
        render_mode: str | None = None,
    ) -> None:
        self.gravity = check_positive("gravity", gravity)
        self.mass = check_positive("mass", mass)
        self.length = check_positive("length", length)
        self.u_max = check_positive("u_max", u_max)
        self.eps1 = check_positive("eps1", eps1)
        self.eps2 = check_positive("eps2", eps2)
        self.theta_ref = check_finite("theta_ref", theta_ref)
        if not 0.0 < cone <= math.pi:
            raise ArgumentError(f"cone must lie in (0, pi], got {cone!r}")
        self.cone = float(cone)
        super().__init__(
            n=2,
            m=1,
            dt=dt,
            action_low=np.array([-self.u_max]),
            action_high=np.array([self.u_max]),
            barriers={
                "sector": AngularSectorBarrier(
                    index=0, center=theta_unsafe, half_width=delta_theta, k_alpha=k_alpha, relative_degree=2
                )
            },
            integrator=integrator,
            positions=(0,),
            velocities=(1,),
            start={"start_theta": start_theta, "start_omega": start_omega},
            terminate_unsafe=terminate_unsafe,
            render_mode=render_mode,
        )
        if max(abs(self.start_low[0] - self.theta_ref), abs(self.start_high[0] - self.theta_ref)) > self.cone:
            raise ArgumentError(
                f"start_theta must lie inside the cone [theta_ref - cone, theta_ref + cone] = "
                f"[{self.theta_ref - self.cone:.4f}, {self.theta_ref + self.cone:.4f}], got {start_theta!r}"
            )

    def drift(self, x: Tensor) -> Tensor:
        """f(x) = [ω, -(g/l) sin θ] (4.4): (b, 2) -> (b, 2)."""
        return torch.stack((x[..., 1], -(self.gravity / self.length) * torch.sin(x[..., 0])), dim=-1)

    def gain(self, x: Tensor) -> Tensor:
        """g(x) = [0, 1/(m l²)]ᵀ (4.4): (b, 2) -> (b, 2, 1)."""
        zero = torch.zeros_like(x[..., 0])
        return torch.stack((zero, zero + 1.0 / (self.mass * self.length**2)), dim=-1).unsqueeze(-1)

    def reward(self, x: Tensor, u: Tensor, x_next: Tensor) -> Tensor:
        """(4.6) at the next state: ε_1 exp(-ε_2 (θ' - θ_ref)²): (b,)."""
        return self.eps1 * torch.exp(-self.eps2 * (x_next[..., 0] - self.theta_ref) ** 2)

    def task_terminal(self, x: Tensor) -> Tensor:
        """Outside the cone, |θ - θ_ref| > cone: (b, 2) -> (b,) bool."""
        return (x[..., 0] - self.theta_ref).abs() > self.cone
