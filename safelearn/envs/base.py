"""Control-affine environments ẋ = f(x) + g(x)u = F(x)ū, F = [f g], ū = [1; u] (thesis (2.2), 3.5).

`ControlAffineEnv` is a gymnasium.Env whose true dynamics are also batched float64 torch functions (`drift`,
`gain`, `dynamics`, `xdot`): the oracle model and the exact CBC use the equations the simulator integrates.

Integrators (one step of length dt, after clipping the action to the box):
- "euler" (default): x' = x + dt·F(x)ū. The finite difference (x' - x)/dt equals F(x)ū exactly (up to
  rounding), so the GP targets are noise-free samples of the control-affine model.
- "semi_implicit": Gym's update for mechanical systems with positions q and velocities v, q̇ = v (the system
  declares which coordinates are which, `positions` and `velocities`, in any order: gymnasium's cart-pole is
  (x, ẋ, θ, θ̇)): velocity first, v' = v + dt·(F(x)ū)_v, then q' = q + dt·v'. The finite difference then differs
  from F(x)ū by O(dt). A system that declares no positions cannot use it.
The environment's state limits (`_clip_state`) are applied after the step (and, for "semi_implicit", also to
the intermediate velocity, as Gym does); a transition in which any limit was active is flagged `clipped`.

GP data (thesis 3.5, "finite differences"): each step reports info["xdot"] = (x' - x)/dt, the forward finite
difference of consecutive states, to be regressed on (x, u); info["clipped"] marks transitions that are not
control-affine and must not be used as data; info["safe"] is h_j(x') >= 0 for every barrier of the system's set;
info["action"] is the applied (clipped) action.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from numbers import Real
from typing import Any, ClassVar, NamedTuple

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from torch import Tensor

from safelearn.barriers import Barrier, BarrierSet, check_k_alpha
from safelearn.errors import ArgumentError

INTEGRATORS = ("euler", "semi_implicit")


class Transition(NamedTuple):
    """One batched integrator step.

    Attributes:
        state: (b, n) next state x' (after the state limits).
        clipped: (b,) bool, a state limit was active (the step is not control-affine).
        action: (b, m) the applied action, clipped to the action box.
    """

    state: Tensor
    clipped: Tensor
    action: Tensor


def as_number(name: str, value: Any) -> float:
    """Return float(value), or raise an ArgumentError naming it if it is not a number (a string, a list, ...)."""
    if isinstance(value, bool) or not isinstance(value, Real):
        raise ArgumentError(f"{name} must be a number, got {value!r}")
    return float(value)


def check_finite(name: str, value: float) -> float:
    """Return float(value) if it is finite, else raise an ArgumentError naming it."""
    value = as_number(name, value)
    if not math.isfinite(value):
        raise ArgumentError(f"{name} must be finite, got {value!r}")
    return value


def check_positive(name: str, value: float, allow_inf: bool = False) -> float:
    """Return float(value) if it is > 0 (and finite unless allow_inf), else raise an ArgumentError naming it."""
    value = as_number(name, value)
    if not value > 0.0 or (math.isinf(value) and not allow_inf):
        allowed = "a positive number (inf allowed)" if allow_inf else "a finite positive number"
        raise ArgumentError(f"{name} must be {allowed}, got {value!r}")
    return value


def check_nonnegative(name: str, value: float) -> float:
    """Return float(value) if it is finite and >= 0, else raise an ArgumentError naming it."""
    value = as_number(name, value)
    if not (math.isfinite(value) and value >= 0.0):
        raise ArgumentError(f"{name} must be finite and >= 0, got {value!r}")
    return value


def check_bool(name: str, value: Any) -> bool:
    """Return value if it is a bool (numpy's too), else raise an ArgumentError naming it (no truthy strings)."""
    if not isinstance(value, bool | np.bool_):
        raise ArgumentError(f"{name} must be true or false, got {value!r}")
    return bool(value)


def check_gains(name: str, value: Any, relative_degree: int) -> tuple[float, ...]:
    """Return ECBF gains (k_1, ..., k_r) as a tuple if they pass `safelearn.barriers.check_k_alpha`, else raise."""
    check_k_alpha(value, relative_degree, name=name)
    return tuple(float(v) for v in value)


def check_range(name: str, value: Any, strict: bool = False) -> tuple[float, float]:
    """Return (low, high) if value is a finite pair with low <= high (low < high if strict), else raise."""
    try:
        low, high = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ArgumentError(f"{name} must be a pair (low, high), got {value!r}") from None
    if not (math.isfinite(low) and math.isfinite(high) and (low < high if strict else low <= high)):
        order = "low < high" if strict else "low <= high"
        raise ArgumentError(f"{name} must be a finite pair with {order}, got {value!r}")
    return low, high


class ControlAffineEnv(gymnasium.Env[np.ndarray, np.ndarray], ABC):
    """Base class of a control-affine system ẋ = f(x) + g(x)u with a set of barriers h_j and box actions.

    Subclasses implement `drift`, `gain` and `reward`, and optionally `task_terminal` (default: `goal`),
    `goal` (default: none) and `_clip_state` (default: no limits); they validate their own constructor
    arguments (with `check_finite`, `check_positive`, `check_nonnegative`, `check_range`, `check_bool`,
    `check_gains`) and pass the rest here. The base owns the render-mode check, the integrator,
    `terminate_unsafe` (`terminal`) and the start box (`sample_initial_state`; refused where it reaches into the
    unsafe set). All torch methods take batched float64 tensors: x (b, n), u (b, m). A subclass becomes a
    registered system with `safelearn.envs.registry.register_system`.

    Args:
        n: state dimension.
        m: action dimension.
        dt: integration step (> 0).
        action_low: (m,) lower action bounds.
        action_high: (m,) upper action bounds (> action_low).
        barriers: the control barrier functions of the safe set C = ∩_j {h_j >= 0}: a Barrier, a sequence, a
            mapping name -> Barrier or a BarrierSet (`env.barriers`).
        integrator: "euler" or "semi_implicit" (the latter needs `positions` and `velocities`).
        start: one (low, high) range per state coordinate, in order, keyed by the subclass's argument name
            (used in error messages); reset draws x_i ~ U(low_i, high_i). Must lie in the observation box.
        observation_low: (n,) lower observation bounds (may be -inf; default all -inf).
        observation_high: (n,) upper observation bounds (may be inf; default all inf).
        positions: the coordinates q of a mechanical system, q̇ = v (default: none declared).
        velocities: the coordinates v, one per position, in the same order.
        terminate_unsafe: the episode also ends when some h_j(x') < 0.
        render_mode: must be None (no rendering).
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": []}
    # set by `register_system`: the registry name, the gymnasium id and its episode limit
    system_name: ClassVar[str]
    gym_id: ClassVar[str]
    max_episode_steps: ClassVar[int]

    def __init__(
        self,
        *,
        n: int,
        m: int,
        dt: float,
        action_low: np.ndarray,
        action_high: np.ndarray,
        barriers: Barrier | Sequence[Barrier] | Mapping[str, Barrier] | BarrierSet,
        integrator: str,
        start: Mapping[str, Sequence[float]],
        observation_low: np.ndarray | None = None,
        observation_high: np.ndarray | None = None,
        positions: Sequence[int] = (),
        velocities: Sequence[int] = (),
        terminate_unsafe: bool = False,
        render_mode: str | None = None,
    ) -> None:
        super().__init__()
        if render_mode is not None:
            raise ArgumentError(
                f"render_mode must be None ({type(self).__name__} does not render), got {render_mode!r}"
            )
        self.dt = check_positive("dt", dt)
        if integrator not in INTEGRATORS:
            raise ArgumentError(f"integrator must be one of {INTEGRATORS}, got {integrator!r}")
        self.positions, self.velocities = self._mechanical(n, positions, velocities)
        if integrator == "semi_implicit" and not self.positions:
            raise ArgumentError(
                f"integrator 'semi_implicit' needs the system to declare its positions and velocities (q̇ = v); "
                f"{type(self).__name__} declares none: use integrator 'euler'"
            )
        low = np.asarray(action_low, dtype=np.float64).reshape(m)
        high = np.asarray(action_high, dtype=np.float64).reshape(m)
        if not (np.all(np.isfinite(low)) and np.all(np.isfinite(high)) and np.all(low < high)):
            raise ArgumentError(f"action bounds must be finite with low < high, got low={low}, high={high}")
        obs_low = np.full(n, -np.inf) if observation_low is None else observation_low
        obs_high = np.full(n, np.inf) if observation_high is None else observation_high
        self.n = n
        self.m = m
        self.integrator = integrator
        self.barriers = BarrierSet(barriers)
        self.terminate_unsafe = check_bool("terminate_unsafe", terminate_unsafe)
        self.action_low = low
        self.action_high = high
        self._u_low = torch.as_tensor(low)
        self._u_high = torch.as_tensor(high)
        self.action_space = spaces.Box(low=low, high=high, shape=(m,), dtype=np.float64)
        self.observation_space = spaces.Box(
            low=np.asarray(obs_low, dtype=np.float64),
            high=np.asarray(obs_high, dtype=np.float64),
            shape=(n,),
            dtype=np.float64,
        )
        self.start_low, self.start_high = self._start_box(start)
        self._check_start_safe(start)
        self.state: np.ndarray | None = None

    @staticmethod
    def _mechanical(
        n: int, positions: Sequence[int], velocities: Sequence[int]
    ) -> tuple[tuple[int, ...], ...]:
        """Validate the position and velocity coordinates: two equally long tuples of distinct indices < n."""
        q, v = tuple(int(i) for i in positions), tuple(int(i) for i in velocities)
        indices = q + v
        if len(q) != len(v) or len(set(indices)) != len(indices) or not all(0 <= i < n for i in indices):
            raise ArgumentError(
                f"positions={list(q)} and velocities={list(v)} must be equally long lists of distinct state "
                f"coordinates in [0, {n}), velocity j the derivative of position j"
            )
        return q, v

    def _start_box(self, start: Mapping[str, Sequence[float]]) -> tuple[np.ndarray, np.ndarray]:
        """Validate the per-coordinate start ranges: ((n,) low, (n,) high) inside the observation box."""
        if len(start) != self.n:
            raise ArgumentError(
                f"start needs one (low, high) range per state coordinate ({self.n}), got {start!r}"
            )
        low, high = np.empty(self.n), np.empty(self.n)
        box_low, box_high = self.observation_space.low, self.observation_space.high
        for i, (name, value) in enumerate(start.items()):
            low[i], high[i] = check_range(name, value)
            if not (box_low[i] <= low[i] and high[i] <= box_high[i]):
                raise ArgumentError(
                    f"{name} must lie in the observation bounds [{box_low[i]}, {box_high[i]}] of state "
                    f"coordinate {i}, got {value!r}"
                )
        return low, high

    def _check_start_safe(self, start: Mapping[str, Sequence[float]]) -> None:
        """Refuse a start box reaching into the unsafe set, on a grid of 3 values per coordinate (2 and the centre
        where 3ⁿ > 6561: the corners decide it for half-space barriers, a convex safe set). NaN h is unsafe."""
        levels = 3 if 3**self.n <= 6561 else 2 if self.n <= 16 else 1  # at most 2^16 states
        grid = self.start_grid([levels] * self.n, centre=True)
        h = self.barriers.h(grid)
        bad = ~(h >= 0).all(1)
        if bool(bad.any()):
            i = int(bad.nonzero()[0, 0])
            j = int(torch.nan_to_num(h[i], nan=-math.inf).argmin())
            raise ArgumentError(
                f"the start box ({', '.join(start)}) must lie in the safe set; it holds the state "
                f"{[round(v, 6) for v in grid[i].tolist()]}, where barrier {self.barriers.names[j]!r} has "
                f"h = {float(h[i, j]):.3g} < 0"
            )

    # ---- true dynamics (batched, torch) -------------------------------------------------------------

    @abstractmethod
    def drift(self, x: Tensor) -> Tensor:
        """Drift f(x): (b, n) -> (b, n). Row-wise and torch.func (vmap/grad) compatible."""

    @abstractmethod
    def gain(self, x: Tensor) -> Tensor:
        """Input gain g(x): (b, n) -> (b, n, m)."""

    def dynamics(self, x: Tensor) -> Tensor:
        """F(x) = [f(x) g(x)]: (b, n) -> (b, n, 1+m)."""
        return torch.cat((self.drift(x).unsqueeze(-1), self.gain(x)), dim=-1)

    def xdot(self, x: Tensor, u: Tensor) -> Tensor:
        """Continuous-time ẋ = f(x) + g(x)u = F(x)ū: (b, n), (b, m) -> (b, n). No clipping."""
        return self.drift(x) + (self.gain(x) @ u.unsqueeze(-1)).squeeze(-1)

    def _clip_state(self, x: Tensor) -> tuple[Tensor, Tensor]:
        """Apply the state limits: (b, n) -> ((b, n), (b,) bool active). Default: no limits."""
        return x, torch.zeros(x.shape[:-1], dtype=torch.bool, device=x.device)

    def clip_action(self, u: Tensor) -> Tensor:
        """Clip actions to the box [action_low, action_high]: (b, m) -> (b, m)."""
        return torch.clamp(u, self._u_low.to(u), self._u_high.to(u))

    def transition(self, x: Tensor, u: Tensor) -> Transition:
        """One integrator step from x under the (clipped) action u, see the module docstring."""
        if x.ndim != 2 or x.shape[-1] != self.n or u.ndim != 2 or u.shape != (x.shape[0], self.m):
            raise ArgumentError(
                f"x must be (batch, {self.n}) and u (batch, {self.m}), "
                f"got {tuple(x.shape)} and {tuple(u.shape)}"
            )
        u = self.clip_action(u.to(x))
        x_next, clipped = self.integrate(x, self.xdot(x, u))
        return Transition(x_next, clipped, u)

    def integrate(self, x: Tensor, xdot: Tensor) -> tuple[Tensor, Tensor]:
        """One step of the env's integrator and state limits with a given ẋ: (b, n), (b, n) -> ((b, n), (b,)).

        The true system calls it with ẋ = F(x)ū; a model rollout with ẋ = F̂(x)ū, so that model and system
        share the integrator and the known state limits.
        """
        if self.integrator == "euler":
            return self._clip_state(x + self.dt * xdot)
        # semi_implicit: every coordinate but the positions first (Euler), then q' = q + dt·v'
        q, v = list(self.positions), list(self.velocities)
        mid = x + self.dt * xdot
        mid[:, q] = x[:, q]
        mid, clipped_mid = self._clip_state(mid)
        x_next = mid.clone()
        x_next[:, q] = x[:, q] + self.dt * mid[:, v]
        x_next, clipped = self._clip_state(x_next)
        return x_next, clipped | clipped_mid

    def next_state(self, x: Tensor, u: Tensor) -> Tensor:
        """x' after one integrator step incl. the state limits (action clipped to the box): (b, n)."""
        return self.transition(x, u).state

    def is_safe(self, x: Tensor) -> Tensor:
        """h_j(x) >= 0 for every barrier of the env's set: (b, n) -> (b,) bool."""
        return self.barriers.is_safe(x)

    @abstractmethod
    def reward(self, x: Tensor, u: Tensor, x_next: Tensor) -> Tensor:
        """Reward of the transition (x, u) -> x_next: (b,)."""

    def terminal(self, x: Tensor) -> Tensor:
        """Whether x ends the episode: `task_terminal`, or unsafe when terminate_unsafe: (b, n) -> (b,) bool."""
        done = self.task_terminal(x)
        if self.terminate_unsafe:
            done = done | ~self.is_safe(x)
        return done

    def task_terminal(self, x: Tensor) -> Tensor:
        """Whether x ends the episode for the task itself: (b, n) -> (b,) bool (default: `goal`)."""
        return self.goal(x)

    def goal(self, x: Tensor) -> Tensor:
        """Whether x is a goal state of the task: (b, n) -> (b,) bool (none by default)."""
        return torch.zeros(x.shape[:-1], dtype=torch.bool)

    def sample_initial_state(self, rng: np.random.Generator) -> np.ndarray:
        """Draw a start state x_i ~ U(start_low_i, start_high_i), i = 1..n, in order from rng: (n,) float64."""
        return rng.uniform(self.start_low, self.start_high)

    def start_grid(self, counts: Sequence[int], centre: bool = False) -> Tensor:
        """Evenly spaced start states over the start box: counts[i] values of coordinate i (1: the midpoint,
        also the only value of a coordinate whose range is a point), all combinations: (Π counts, n) float64,
        the last coordinate varying fastest. With ``centre`` the box's centre follows as one more start unless
        the grid holds it (the 2ⁿ corners and the centre: counts [2] * n)."""
        counts = [int(c) for c in counts]
        if len(counts) != self.n or any(c < 1 for c in counts):
            raise ArgumentError(
                f"counts must be {self.n} integers >= 1 (one per state coordinate); got {counts!r}"
            )
        axes = [
            torch.linspace(float(lo), float(hi), c, dtype=torch.float64)
            if c > 1
            else torch.tensor([0.5 * (lo + hi)], dtype=torch.float64)
            for lo, hi, c in zip(self.start_low, self.start_high, counts, strict=True)
        ]
        grid = torch.cartesian_prod(*axes).reshape(-1, self.n)
        middle = torch.as_tensor(0.5 * (self.start_low + self.start_high))[None]
        if not centre or (grid == middle).all(-1).any():
            return grid
        return torch.cat((grid, middle))

    # ---- gymnasium API --------------------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset to options["state"] if given, else to `sample_initial_state(self.np_random)`."""
        super().reset(seed=seed)
        if options is not None and options.get("state") is not None:
            state = np.array(options["state"], dtype=np.float64)
            if state.shape != (self.n,) or not np.all(np.isfinite(state)):
                raise ArgumentError(
                    f"options['state'] must be a finite array of shape ({self.n},), got {state!r}"
                )
        else:
            state = np.asarray(self.sample_initial_state(self.np_random), dtype=np.float64).reshape(self.n)
        self.state = state
        return state.copy(), {"safe": bool(self.is_safe(torch.as_tensor(state)[None])[0])}

    def step(self, action: np.ndarray) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Advance one step; info has "xdot" ((x'-x)/dt), "safe", "clipped", "action" (applied) and "goal"."""
        if self.state is None:
            raise RuntimeError("call reset() before step()")
        a = np.asarray(action, dtype=np.float64)
        if a.size != self.m or not np.all(np.isfinite(a)):
            raise ArgumentError(f"action must be a finite array of {self.m} values, got {action!r}")
        x = torch.as_tensor(self.state).unsqueeze(0)
        tr = self.transition(x, torch.as_tensor(a.reshape(1, self.m)))
        xdot = (tr.state - x) / self.dt  # forward finite difference, the GP target (thesis 3.5)
        info = {
            "xdot": xdot[0].numpy().copy(),
            "safe": bool(self.is_safe(tr.state)[0]),
            "clipped": bool(tr.clipped[0]),
            "action": tr.action[0].numpy().copy(),
            "goal": bool(self.goal(tr.state)[0]),
        }
        reward = float(self.reward(x, tr.action, tr.state)[0])
        terminated = bool(self.terminal(tr.state)[0])
        self.state = tr.state[0].numpy().copy()
        return self.state.copy(), reward, terminated, False, info
