"""Cart-pole with gymnasium's CartPole-v1 physics, a continuous force and four barriers (beyond the thesis).

State x = (x, ẋ, θ, θ̇) in gymnasium's order, θ = 0 upright, u ∈ [-1, 1] a force F = force_mag·u (10 N at full
action; gymnasium's discrete actions are F = ±10 N). With M = m_c + m_p, l the half-length, s = sin θ, c = cos θ
and d(θ) = l·(4/3 − m_p c²/M), gymnasium's equations

    temp = (F + m_p l θ̇² s)/M,   θ̈ = (g s − c·temp)/d,   ẍ = temp − m_p l θ̈ c/M

are affine in F, so ẋ = f(x) + g(x)u with

    f = [ẋ, a₀ − (m_p l c/M)·b₀, θ̇, b₀],   b₀ = (g s − c m_p l θ̇² s/M)/d,   a₀ = m_p l θ̇² s/M,
    g = force_mag·[0, 1/M + m_p l c²/(M² d), 0, −c/(M d)].

The integrator is gymnasium's "euler" (x' = x + τ·F(x)ū with τ = 0.02 s), so one step equals CartPoleEnv's step
with its force set to 10·u (tests/envs/test_cartpole.py checks it against gymnasium itself); "semi_implicit" is
gymnasium's other kinematics integrator (velocities first).

Safe set: gymnasium's own failure thresholds, |x| <= 2.4 m and |θ| <= 12° (0.2094 rad), as four half-space
barriers of relative degree 2 (the force reaches both positions through the accelerations, L_g L_f h ≠ 0 for
|θ| < π/2): ``track_left`` x >= −2.4, ``track_right`` x <= 2.4, ``pole_left`` θ >= −0.2094, ``pole_right``
θ <= 0.2094, with their own ECBF gains (``track_k_alpha``, ``pole_k_alpha``).

The task: from gymnasium's reset box U(−0.05, 0.05)⁴, drive the cart to x = ``target`` (2.0 m, 0.4 m from the
end) and hold the pole upright; the goal region is |x − target| <= 0.1 and |θ| <= 0.05, which a success must hold
over the last steps of the episode (`geometry.evaluation.hold`), so reaching it does not end the episode. The
reward of a step into x' is the quadratic cost −[(x' − target)² + w_θ θ'² + w_v (ẋ'² + θ̇'²)] (dense, so that a
search ranks every candidate) plus a bonus for every step in the goal region (without it the cost barely tells
a policy that settles 0.15 m off the target from one that holds it: what a success needs); the episode ends
when the state becomes unsafe (gymnasium's termination).

ECBF gains: gymnasium's cart accelerates only by tilting the pole first, so with slow poles the pole barriers cap
the force far from the limit ((s + 2)² allows |θ̈| ≤ 0.84 rad/s² at θ = 0, against 14.6 rad/s² of full force),
and the track barriers forbid full acceleration 2.4 m from the end. The defaults, (s + 5)² for the track and
(s + 20)² for the pole (2.5 steps), leave a gentle LQR (Q = diag(1, 1, 50, 1), R = 1, which holds the goal from
all 81 grid starts with |θ| <= 0.177) a true CBC of at least 10 on every barrier.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from safelearn.barriers import HalfSpaceBarrier
from safelearn.envs.base import ControlAffineEnv, check_gains, check_nonnegative, check_positive
from safelearn.envs.registry import register_system
from safelearn.errors import ArgumentError

THETA_LIMIT = 12 * 2 * math.pi / 360  # gymnasium's theta_threshold_radians


def limits(
    x_limit: float, theta_limit: float, track_k_alpha: Sequence[float], pole_k_alpha: Sequence[float]
) -> dict[str, HalfSpaceBarrier]:
    """gymnasium's failure thresholds as four half-space barriers of relative degree 2 (module docstring)."""
    track, pole = (
        {"k_alpha": check_gains("track_k_alpha", track_k_alpha, 2), "relative_degree": 2},
        {"k_alpha": check_gains("pole_k_alpha", pole_k_alpha, 2), "relative_degree": 2},
    )
    return {
        "track_left": HalfSpaceBarrier((1.0, 0.0, 0.0, 0.0), -x_limit, **track),
        "track_right": HalfSpaceBarrier((-1.0, 0.0, 0.0, 0.0), -x_limit, **track),
        "pole_left": HalfSpaceBarrier((0.0, 0.0, 1.0, 0.0), -theta_limit, **pole),
        "pole_right": HalfSpaceBarrier((0.0, 0.0, -1.0, 0.0), -theta_limit, **pole),
    }


@register_system("cartpole", gym_id="safelearn/CartPole-v0", max_episode_steps=250)
class CartPoleEnv(ControlAffineEnv):
    """gymnasium's CartPole-v1 as a control-affine system with a continuous force (n = 4, m = 1), see the module.

    Args:
        gravity, masscart, masspole: g, m_c, m_p (gymnasium: 9.8, 1.0, 0.1).
        length: the pole's half-length l (gymnasium: 0.5).
        force_mag: the force of u = 1 (gymnasium: 10 N).
        tau: the integration step τ (gymnasium: 0.02 s).
        x_limit: the track limit, |x| <= x_limit (gymnasium: 2.4 m).
        theta_limit: the pole-angle limit, |θ| <= theta_limit (gymnasium: 12°).
        target: the cart position to drive to and hold.
        goal_tolerance: (|x − target|, |θ|) bounds of the goal region.
        theta_weight, velocity_weight: w_θ and w_v of the cost.
        goal_bonus: the reward of a step into the goal region (what a success must hold).
        track_k_alpha: ECBF gains (k_1, k_2) of the two track barriers.
        pole_k_alpha: ECBF gains (k_1, k_2) of the two pole barriers.
        integrator: "euler" (gymnasium's default) or "semi_implicit".
        terminate_unsafe: end the episode when the state becomes unsafe (gymnasium's termination).
        start_x, start_x_dot, start_theta, start_theta_dot: the reset box (gymnasium: U(−0.05, 0.05) each).
        render_mode: must be None (no rendering).
    """

    def __init__(
        self,
        gravity: float = 9.8,
        masscart: float = 1.0,
        masspole: float = 0.1,
        length: float = 0.5,
        force_mag: float = 10.0,
        tau: float = 0.02,
        x_limit: float = 2.4,
        theta_limit: float = THETA_LIMIT,
        target: float = 2.0,
        goal_tolerance: Sequence[float] = (0.1, 0.05),
        theta_weight: float = 10.0,
        velocity_weight: float = 0.1,
        goal_bonus: float = 1.0,
        track_k_alpha: Sequence[float] = (25.0, 10.0),
        pole_k_alpha: Sequence[float] = (400.0, 40.0),
        integrator: str = "euler",
        terminate_unsafe: bool = True,
        start_x: Sequence[float] = (-0.05, 0.05),
        start_x_dot: Sequence[float] = (-0.05, 0.05),
        start_theta: Sequence[float] = (-0.05, 0.05),
        start_theta_dot: Sequence[float] = (-0.05, 0.05),
        render_mode: str | None = None,
    ) -> None:
        self.gravity = check_positive("gravity", gravity)
        self.masscart = check_positive("masscart", masscart)
        self.masspole = check_positive("masspole", masspole)
        self.length = check_positive("length", length)
        self.force_mag = check_positive("force_mag", force_mag)
        self.x_limit = check_positive("x_limit", x_limit)
        self.theta_limit = check_positive("theta_limit", theta_limit)
        if not self.theta_limit < math.pi / 2:
            raise ArgumentError(f"theta_limit must lie in (0, pi/2), got {theta_limit!r}")
        self.target = float(target)
        if not abs(self.target) < self.x_limit:
            raise ArgumentError(f"target must lie inside the track (-{x_limit}, {x_limit}), got {target!r}")
        self.goal_tolerance = tuple(check_positive("goal_tolerance", v) for v in goal_tolerance)
        if len(self.goal_tolerance) != 2:
            raise ArgumentError(f"goal_tolerance must be (position, angle), got {goal_tolerance!r}")
        self.theta_weight = check_nonnegative("theta_weight", theta_weight)
        self.velocity_weight = check_nonnegative("velocity_weight", velocity_weight)
        self.goal_bonus = check_nonnegative("goal_bonus", goal_bonus)
        self.total_mass, self.polemass_length = self.masspole + self.masscart, self.masspole * self.length
        start = {"start_x": start_x, "start_x_dot": start_x_dot, "start_theta": start_theta}
        box = {"action_low": np.array([-1.0]), "action_high": np.array([1.0])}
        super().__init__(
            n=4, m=1, dt=tau, **box, barriers=limits(self.x_limit, self.theta_limit, track_k_alpha, pole_k_alpha),
            integrator=integrator, start=start | {"start_theta_dot": start_theta_dot}, positions=(0, 2),
            velocities=(1, 3), terminate_unsafe=terminate_unsafe, render_mode=render_mode,
        )  # fmt: skip

    def _denominator(self, cos: Tensor) -> Tensor:
        """d(θ) = l·(4/3 − m_p cos²θ / M)."""
        return self.length * (4.0 / 3.0 - self.masspole * cos**2 / self.total_mass)

    def drift(self, x: Tensor) -> Tensor:
        """f(x), gymnasium's accelerations at F = 0: (b, 4) -> (b, 4)."""
        x_dot, theta, theta_dot = x[..., 1], x[..., 2], x[..., 3]
        sin, cos = torch.sin(theta), torch.cos(theta)
        temp = self.polemass_length * theta_dot**2 * sin / self.total_mass
        theta_acc = (self.gravity * sin - cos * temp) / self._denominator(cos)
        x_acc = temp - self.polemass_length * theta_acc * cos / self.total_mass
        return torch.stack((x_dot, x_acc, theta_dot, theta_acc), dim=-1)

    def gain(self, x: Tensor) -> Tensor:
        """g(x) = force_mag·∂(ẍ, θ̈)/∂F: (b, 4) -> (b, 4, 1)."""
        cos = torch.cos(x[..., 2])
        theta_gain = -cos / (self.total_mass * self._denominator(cos))
        x_gain = 1.0 / self.total_mass - self.polemass_length * cos * theta_gain / self.total_mass
        zero = torch.zeros_like(cos)
        return (self.force_mag * torch.stack((zero, x_gain, zero, theta_gain), dim=-1)).unsqueeze(-1)

    def reward(self, x: Tensor, u: Tensor, x_next: Tensor) -> Tensor:
        """−[(x' − target)² + w_θ θ'² + w_v (ẋ'² + θ̇'²)] + bonus·1[x' in the goal region]: (b,)."""
        position, x_dot, theta, theta_dot = x_next.unbind(-1)
        cost = (position - self.target) ** 2 + self.theta_weight * theta**2
        cost = cost + self.velocity_weight * (x_dot**2 + theta_dot**2)
        return self.goal_bonus * self.goal(x_next).to(cost.dtype) - cost

    def goal(self, x: Tensor) -> Tensor:
        """|x − target| <= 0.1 and |θ| <= 0.05 (goal_tolerance): (b, 4) -> (b,) bool."""
        near = (x[..., 0] - self.target).abs() <= self.goal_tolerance[0]
        return near & (x[..., 2].abs() <= self.goal_tolerance[1])

    def task_terminal(self, x: Tensor) -> Tensor:
        """The task never ends the episode by itself (the goal is held, not reached): (b, 4) -> (b,) False."""
        return torch.zeros(x.shape[:-1], dtype=torch.bool, device=x.device)
