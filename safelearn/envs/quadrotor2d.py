"""Planar quadrotor, safe-control-gym's 2-D quadrotor with Crazyflie constants, two inputs (beyond the thesis).

State x = (x, ẋ, z, ż, θ, θ̇) (safe-control-gym's order: horizontal and vertical position, pitch θ), action
u ∈ [−1, 1]², the normalised thrusts of the two rotors, T_i = (1 + u_i)·T_max/2 ∈ [0, T_max]. The equations

    ẍ = (T₁ + T₂) sin θ / m,   z̈ = (T₁ + T₂) cos θ / m − g,   θ̈ = (T₂ − T₁) L / I_yy

are affine in u, since T_i = T_max/2 + (T_max/2)·u_i: the half thrust of each rotor belongs to the drift, so
ẋ = f(x) + g(x)u with, writing a = T_max/(2m) and b = T_max L/(2 I_yy),

    f = [ẋ, 2a sin θ, ż, 2a cos θ − g, θ̇, 0],
    g = [[0, 0], [a sin θ, a sin θ], [0, 0], [a cos θ, a cos θ], [0, 0], [−b, b]].

Crazyflie constants (safe-control-gym): m = 0.027 kg, L = 0.0397 m, I_yy = 1.4·10⁻⁵ kg·m², T_max = 0.2 N,
g = 9.81 m/s², so hover needs u_i = mg/T_max − 1 = 0.324 on both rotors, full thrust climbs at 5.0 m/s², and a
full differential thrust turns at 2b = 567 rad/s². Explicit Euler, dt = 0.02 s (x' = x + dt·F(x)ū exactly); the
positions (x, z, θ) and velocities (ẋ, ż, θ̇) are declared for the semi-implicit step.

Safe set: the floor z >= 0.1 m and the tilt |θ| <= 0.5 rad, as three half-space barriers of relative degree 2
(L_g h = 0 for each: u enters only the accelerations). ``floor`` h = z − 0.1 has L_g L_f h = a cos θ·(1, 1), the
thrust's authority (≠ 0 for |θ| < π/2); ``tilt_left`` h = θ + 0.5 and ``tilt_right`` h = 0.5 − θ have
L_g L_f h = ±b·(−1, 1), the torque's.

The task: from the hover box x ∈ ±0.1, z ∈ 1 ± 0.1 and ẋ, ż, θ, θ̇ each ± 0.05, fly to (x, z) = ``target``
(1.0, 0.2), 10 cm above the floor, and hold it, 250 steps. The goal region is ‖(x, z) − target‖ <= 0.1 and
|θ| <= 0.1; a success holds it over the last 50 steps (`geometry.evaluation.hold`) from every start of the
evaluation grid (the box's 64 corners and its centre). The reward of a step into x' is the quadratic cost
−[‖(x', z') − target‖² + w_θ θ'² + w_v (ẋ'² + ż'² + θ̇'²)] plus a bonus for every step in the goal region (the
cart-pole's lesson: the cost alone lets a policy settle off target); the episode ends when the state becomes
unsafe.

ECBF gains: the true CBC along the trajectories of the system's gentle LQR about hover at the target (Q = I,
R = 20 I on the linearisation, conf/env/quadrotor2d.yaml; it holds the goal from all 65 starts with |θ| <= 0.153)
is at least 6.3 m/s² on the floor with (s + 8)² and at least 87 rad/s² on the tilt with (s + 20)² (0.15 of a unit
of differential thrust). Slower poles cap the inputs below what the LQR uses: (s + 10)² on the tilt breaks its
condition by up to 79 rad/s², and (s + 5)² on the floor leaves 2.5 m/s² at the end of the descent.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from safelearn.barriers import HalfSpaceBarrier
from safelearn.envs.base import ControlAffineEnv, check_gains, check_nonnegative, check_positive
from safelearn.envs.registry import register_system
from safelearn.errors import ArgumentError


def limits(
    floor: float, tilt_limit: float, floor_k_alpha: Sequence[float], tilt_k_alpha: Sequence[float]
) -> dict[str, HalfSpaceBarrier]:
    """The floor z >= floor and the tilt |θ| <= tilt_limit as three half-space barriers of relative degree 2."""
    low = {"k_alpha": check_gains("floor_k_alpha", floor_k_alpha, 2)}
    tilt = {"k_alpha": check_gains("tilt_k_alpha", tilt_k_alpha, 2)}
    return {
        "floor": HalfSpaceBarrier((0.0, 0.0, 1.0, 0.0, 0.0, 0.0), floor, **low, relative_degree=2),
        "tilt_left": HalfSpaceBarrier((0.0, 0.0, 0.0, 0.0, 1.0, 0.0), -tilt_limit, **tilt, relative_degree=2),
        "tilt_right": HalfSpaceBarrier(
            (0.0, 0.0, 0.0, 0.0, -1.0, 0.0), -tilt_limit, **tilt, relative_degree=2
        ),
    }


@register_system("quadrotor2d", gym_id="safelearn/Quadrotor2D-v0", max_episode_steps=250)
class Quadrotor2DEnv(ControlAffineEnv):
    """safe-control-gym's planar quadrotor as a control-affine system (n = 6, m = 2), see the module.

    Args:
        mass, arm, inertia: m, L and I_yy of the Crazyflie (0.027 kg, 0.0397 m, 1.4e-5 kg m²).
        gravity: g (9.81 m/s²).
        max_thrust: T_max of one rotor, T_i = (1 + u_i)·T_max/2 (0.2 N).
        dt: the integration step (0.02 s).
        floor: the floor, z >= floor (0.1 m).
        tilt_limit: the tilt limit, |θ| <= tilt_limit (0.5 rad).
        target: the (x, z) to fly to and hold.
        goal_tolerance: (‖(x, z) − target‖, |θ|) bounds of the goal region.
        theta_weight, velocity_weight: w_θ and w_v of the cost.
        goal_bonus: the reward of a step into the goal region (what a success must hold).
        floor_k_alpha: ECBF gains (k_1, k_2) of the floor barrier.
        tilt_k_alpha: ECBF gains (k_1, k_2) of the two tilt barriers.
        integrator: "euler" (the issue's explicit Euler) or "semi_implicit".
        terminate_unsafe: end the episode when the state becomes unsafe.
        start_x, start_x_dot, start_z, start_z_dot, start_theta, start_theta_dot: the reset (hover) box.
        render_mode: must be None (no rendering).
    """

    def __init__(
        self,
        mass: float = 0.027,
        arm: float = 0.0397,
        inertia: float = 1.4e-5,
        gravity: float = 9.81,
        max_thrust: float = 0.2,
        dt: float = 0.02,
        floor: float = 0.1,
        tilt_limit: float = 0.5,
        target: Sequence[float] = (1.0, 0.2),
        goal_tolerance: Sequence[float] = (0.1, 0.1),
        theta_weight: float = 1.0,
        velocity_weight: float = 0.1,
        goal_bonus: float = 1.0,
        floor_k_alpha: Sequence[float] = (64.0, 16.0),
        tilt_k_alpha: Sequence[float] = (400.0, 40.0),
        integrator: str = "euler",
        terminate_unsafe: bool = True,
        start_x: Sequence[float] = (-0.1, 0.1),
        start_x_dot: Sequence[float] = (-0.05, 0.05),
        start_z: Sequence[float] = (0.9, 1.1),
        start_z_dot: Sequence[float] = (-0.05, 0.05),
        start_theta: Sequence[float] = (-0.05, 0.05),
        start_theta_dot: Sequence[float] = (-0.05, 0.05),
        render_mode: str | None = None,
    ) -> None:
        self.mass, self.arm = check_positive("mass", mass), check_positive("arm", arm)
        self.inertia, self.gravity = check_positive("inertia", inertia), check_positive("gravity", gravity)
        self.max_thrust = check_positive("max_thrust", max_thrust)
        self.floor = check_nonnegative("floor", floor)
        self.tilt_limit = check_positive("tilt_limit", tilt_limit)
        if not self.tilt_limit < np.pi / 2:
            raise ArgumentError(
                f"tilt_limit must lie in (0, pi/2) (thrust keeps authority), got {tilt_limit!r}"
            )
        self.target = tuple(float(v) for v in target)
        if len(self.target) != 2 or not all(np.isfinite(self.target)) or not self.target[1] > self.floor:
            raise ArgumentError(
                f"target must be a finite (x, z) with z above the floor {floor!r}, got {target!r}"
            )
        self.goal_tolerance = tuple(check_positive("goal_tolerance", v) for v in goal_tolerance)
        if len(self.goal_tolerance) != 2:
            raise ArgumentError(f"goal_tolerance must be (distance, angle), got {goal_tolerance!r}")
        self.theta_weight = check_nonnegative("theta_weight", theta_weight)
        self.velocity_weight = check_nonnegative("velocity_weight", velocity_weight)
        self.goal_bonus = check_nonnegative("goal_bonus", goal_bonus)
        start = {"start_x": start_x, "start_x_dot": start_x_dot, "start_z": start_z}
        start |= {"start_z_dot": start_z_dot, "start_theta": start_theta, "start_theta_dot": start_theta_dot}
        box = {"action_low": np.array([-1.0, -1.0]), "action_high": np.array([1.0, 1.0])}
        super().__init__(
            n=6, m=2, dt=dt, **box, barriers=limits(self.floor, self.tilt_limit, floor_k_alpha, tilt_k_alpha),
            integrator=integrator, start=start, positions=(0, 2, 4), velocities=(1, 3, 5),
            terminate_unsafe=terminate_unsafe, render_mode=render_mode,
        )  # fmt: skip

    @property
    def thrust_gain(self) -> float:
        """a = T_max/(2m): the acceleration of one unit of u_i along the body axis."""
        return self.max_thrust / (2.0 * self.mass)

    @property
    def torque_gain(self) -> float:
        """b = T_max L/(2 I_yy): the angular acceleration of one unit of u₂ (and of −u₁)."""
        return self.max_thrust * self.arm / (2.0 * self.inertia)

    def drift(self, x: Tensor) -> Tensor:
        """f(x): gravity and the half thrust of both rotors (u = 0): (b, 6) -> (b, 6)."""
        x_dot, z_dot, theta, theta_dot = x[..., 1], x[..., 3], x[..., 4], x[..., 5]
        thrust = 2.0 * self.thrust_gain
        zero = torch.zeros_like(theta)
        x_acc, z_acc = thrust * torch.sin(theta), thrust * torch.cos(theta) - self.gravity
        return torch.stack((x_dot, x_acc, z_dot, z_acc, theta_dot, zero), dim=-1)

    def gain(self, x: Tensor) -> Tensor:
        """g(x), the thrust terms: (b, 6) -> (b, 6, 2)."""
        theta = x[..., 4]
        a, b = self.thrust_gain, self.torque_gain
        sin, cos, zero = a * torch.sin(theta), a * torch.cos(theta), torch.zeros_like(theta)
        first = torch.stack((zero, sin, zero, cos, zero, zero - b), dim=-1)  # rotor 1
        second = torch.stack((zero, sin, zero, cos, zero, zero + b), dim=-1)  # rotor 2
        return torch.stack((first, second), dim=-1)

    def reward(self, x: Tensor, u: Tensor, x_next: Tensor) -> Tensor:
        """−[‖(x', z') − target‖² + w_θ θ'² + w_v (ẋ'² + ż'² + θ̇'²)] + bonus·1[x' in the goal region]: (b,)."""
        position, x_dot, height, z_dot, theta, theta_dot = x_next.unbind(-1)
        cost = (
            (position - self.target[0]) ** 2 + (height - self.target[1]) ** 2 + self.theta_weight * theta**2
        )
        cost = cost + self.velocity_weight * (x_dot**2 + z_dot**2 + theta_dot**2)
        return self.goal_bonus * self.goal(x_next).to(cost.dtype) - cost

    def goal(self, x: Tensor) -> Tensor:
        """‖(x, z) − target‖ <= 0.1 and |θ| <= 0.1 (goal_tolerance): (b, 6) -> (b,) bool."""
        distance = torch.hypot(x[..., 0] - self.target[0], x[..., 2] - self.target[1])
        return (distance <= self.goal_tolerance[0]) & (x[..., 4].abs() <= self.goal_tolerance[1])

    def task_terminal(self, x: Tensor) -> Tensor:
        """The task never ends the episode by itself (the goal is held, not reached): (b, 6) -> (b,) False."""
        return torch.zeros(x.shape[:-1], dtype=torch.bool, device=x.device)
