"""Mountain Car, thesis (4.1)-(4.3), with Gym's MountainCarContinuous physics by default.

Dynamics (4.1), x = (x_1 position, x_2 velocity), u ∈ [-u_max, u_max]:

    ẋ_1 = x_2,    ẋ_2 = -β cos(3 x_1) + α u,    i.e.  f = [x_2, -β cos(3x_1)],  g = [0, α].

Defaults α = 0.0015, β = 0.0025, dt = 1 (one Gym step is the time unit, DESIGN §4): the thesis prints
α = 3.0, which makes the hill trivial; it runs with `alpha=3.0` (then a smaller dt is advisable).
State limits (Gym): |x_2| <= max_speed, x_1 ∈ [min_position, max_position], x_2 set to 0 at the left wall
when moving left; a step in which any limit is active is flagged `clipped`.

Integrators: "euler" (default) x' = x + dt·F(x)ū, so (x' - x)/dt = F(x)ū on non-clipped steps;
"semi_implicit" is Gym's update (velocity first, then x_1 += dt·x_2'), identical to MountainCarContinuous-v0
for dt = 1 and the default constants. The GP targets are the forward finite differences info["xdot"] =
(x' - x)/dt of consecutive states (thesis 3.5).

Barrier (4.2): h(x) = x_1 - x_1,unsafe with x_1,unsafe = -0.8 (unsafe x_1 < -0.8), relative degree 2.
Reward (4.3) of a step into x': +100 if x'_1 >= goal_position and x'_2 >= goal_velocity (the episode then
terminates), else -ε u² with ε = reward_eps and u the applied (clipped) action.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor

from safelearn.barriers import HalfSpaceBarrier
from safelearn.envs.base import ControlAffineEnv, check_finite, check_nonnegative, check_positive, check_range
from safelearn.envs.registry import register_system
from safelearn.errors import ArgumentError

GOAL_REWARD = 100.0


@register_system("mountain_car", gym_id="safelearn/MountainCar-v0", max_episode_steps=999)  # Gym's 999 steps
class MountainCarEnv(ControlAffineEnv):
    """Mountain Car (4.1)-(4.3) as a control-affine gymnasium environment (n = 2, m = 1).

    Args:
        alpha: input gain α > 0 (Gym's power 0.0015; thesis 3.0).
        beta: hill coefficient β > 0.
        dt: integration step (> 0), in Gym steps.
        u_max: action bound, u ∈ [-u_max, u_max].
        x_unsafe: unsafe for x_1 < x_unsafe, barrier h = x_1 - x_unsafe.
        goal_position: goal x_1 >= goal_position ...
        goal_velocity: ... and x_2 >= goal_velocity.
        reward_eps: action cost ε >= 0 in -ε u².
        max_speed: velocity limit (> 0, inf disables it).
        min_position: left wall.
        max_position: right wall.
        integrator: "euler" or "semi_implicit".
        k_alpha: ECBF gains (k_1, k_2) of the barrier.
        terminate_unsafe: also terminate when h(x') < 0.
        start_position: x_1 ~ U(low, high) at reset.
        start_velocity: x_2 ~ U(low, high) at reset.
        render_mode: must be None (no rendering).
    """

    def __init__(
        self,
        alpha: float = 0.0015,
        beta: float = 0.0025,
        dt: float = 1.0,
        u_max: float = 1.0,
        x_unsafe: float = -0.8,
        goal_position: float = 0.45,
        goal_velocity: float = 0.0,
        reward_eps: float = 0.1,
        max_speed: float = 0.07,
        min_position: float = -1.2,
        max_position: float = 0.6,
        integrator: str = "euler",
        k_alpha: Sequence[float] = (1.0, 2.0),
        terminate_unsafe: bool = False,
        start_position: Sequence[float] = (-0.6, -0.4),
        start_velocity: Sequence[float] = (0.0, 0.0),
        render_mode: str | None = None,
    ) -> None:
        self.alpha = check_positive("alpha", alpha)
        self.beta = check_positive("beta", beta)
        self.u_max = check_positive("u_max", u_max)
        self.max_speed = check_positive("max_speed", max_speed, allow_inf=True)
        self.min_position, self.max_position = check_range(
            "(min_position, max_position)", (min_position, max_position), strict=True
        )
        self.x_unsafe = check_finite("x_unsafe", x_unsafe)
        self.goal_position = check_finite("goal_position", goal_position)
        self.goal_velocity = check_finite("goal_velocity", goal_velocity)
        if not self.min_position < self.goal_position <= self.max_position:
            raise ArgumentError(
                f"goal_position must lie in (min_position, max_position] = ({min_position}, {max_position}], "
                f"got {goal_position!r}"
            )
        self.reward_eps = check_nonnegative("reward_eps", reward_eps)
        super().__init__(
            n=2,
            m=1,
            dt=dt,
            action_low=np.array([-self.u_max]),
            action_high=np.array([self.u_max]),
            barriers={
                "left": HalfSpaceBarrier(
                    normal=(1.0, 0.0), offset=self.x_unsafe, k_alpha=k_alpha, relative_degree=2
                )
            },
            integrator=integrator,
            positions=(0,),
            velocities=(1,),
            start={"start_position": start_position, "start_velocity": start_velocity},
            observation_low=np.array([self.min_position, -self.max_speed]),
            observation_high=np.array([self.max_position, self.max_speed]),
            terminate_unsafe=terminate_unsafe,
            render_mode=render_mode,
        )

    def drift(self, x: Tensor) -> Tensor:
        """f(x) = [x_2, -β cos(3 x_1)] (4.1): (b, 2) -> (b, 2)."""
        return torch.stack((x[..., 1], -self.beta * torch.cos(3.0 * x[..., 0])), dim=-1)

    def gain(self, x: Tensor) -> Tensor:
        """g(x) = [0, α]ᵀ (4.1): (b, 2) -> (b, 2, 1)."""
        zero = torch.zeros_like(x[..., 0])
        return torch.stack((zero, zero + self.alpha), dim=-1).unsqueeze(-1)

    def _clip_state(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Gym's limits: clip velocity and position, stop at the left wall: (b, 2) -> ((b, 2), (b,))."""
        position, velocity = x[..., 0], x[..., 1]
        new_velocity = velocity.clamp(-self.max_speed, self.max_speed)
        new_position = position.clamp(self.min_position, self.max_position)
        at_wall = (new_position <= self.min_position) & (new_velocity < 0.0)
        new_velocity = torch.where(at_wall, torch.zeros_like(new_velocity), new_velocity)
        clipped = (new_position != position) | (new_velocity != velocity)
        return torch.stack((new_position, new_velocity), dim=-1), clipped

    def goal(self, x: Tensor) -> Tensor:
        """Goal reached: x_1 >= goal_position and x_2 >= goal_velocity (4.3): (b, 2) -> (b,) bool."""
        return (x[..., 0] >= self.goal_position) & (x[..., 1] >= self.goal_velocity)

    def reward(self, x: Tensor, u: Tensor, x_next: Tensor) -> Tensor:
        """(4.3): +100 if x_next is a goal state, else -ε‖u‖²: (b,)."""
        cost = -self.reward_eps * (u**2).sum(-1)
        return torch.where(self.goal(x_next), torch.full_like(cost, GOAL_REWARD), cost)
