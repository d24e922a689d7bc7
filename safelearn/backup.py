"""Backup controllers that make the filter's safe set invariant given the input limits (beyond the thesis).

The CBF-QP filter (3.17) certifies one step at a time: the next action satisfies the chance constraint of the
ECBF condition ḧ + k₂ḣ + k₁h ≥ ζ. Where the actuator cannot brake in time the condition becomes infeasible a few
steps before the boundary (the pendulum's 7.5 N·m cannot hold it more than 48.6° from upright; the cart-pole
can stop the cart at the track end only by tilting the pole past its limit; the car's 0.0015 per step cannot
stop a fast swing), the filter falls back, and the state leaves the safe set. A relative-degree-2 ECBF alone
does not know the input limits.

The rule (model-predictive shielding with a backup controller): the action ``a`` the filter chose at x is applied
only if, from its predicted next state x̂' = step(x, M_k(x)ā) under the GP's mean, at least one backup
controller π_j keeps every barrier non-negative along a rollout of ``horizon`` steps on the GP's mean, with only
a fraction ``authority`` of the action box (the rest is the margin for model error: the actual backup acts with
the whole box). A rollout is viable early when it reaches a safe terminal state of the task (the episode ends
safely) or, for an LQR backup, its certified ellipsoid. If no backup is viable from x̂', the action is
overridden by the backup that was viable at the previous step (the one whose plan the state is following), or,
without one, the backup whose rollout from x itself comes closest to safe; with the whole box.

Backups (`BackupRule.kind`):
    "extremes": constant actions at the vertices of the box, π_j(x) = centre + authority·(v_j − centre) (full
        torque either way: what stops a pendulum or a car).
    "lqr": u = clip(u_eq + K_j(x − r_j)) about each reference state r_j (``references``), K_j = −R⁻¹BᵀP_j from
        the continuous algebraic Riccati equation of the GP mean linearised at r_j (Q = diag(``lqr_q``),
        R = ``lqr_r``·I), u_eq the least-squares equilibrium input, refreshed after every refit (`refresh`);
        its ellipsoid {(x − r)ᵀP(x − r) ≤ c} lies inside the linearised safe set at half its distance from r and
        inside the unsaturated region, where the linearised closed loop is invariant.
With ``turn`` (the car: under a constant action a conservative oscillator in x₁, its barrier monotone in x₁) a
rollout is also viable once its barrier has passed a local minimum: the orbit's closest approach is that turning
point, and later swings repeat it (energy conserved up to the integrator, left to the authority margin and to
the check repeated every step).

`Shield` is the CBF-QP filter followed by this rule, for one trajectory (`filter`) or a batch (`filter_batch`,
the interface `evaluate_policy` deploys a policy behind): what `safelearn.wrappers.SafetyFilter` applies.

The rule holds under the model's mean (a model that is wrong by more than the authority margin can still be
overruled by the world); the per-step cone of the QP filter is the part that accounts for the GP's variance.
Non-finite model output makes a backup not viable; if no backup can be evaluated at all, the filter's action
stands (fail safe as the filter: something is always applied).
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
import torch
from torch import Tensor

from safelearn.envs.base import ControlAffineEnv
from safelearn.errors import ArgumentError
from safelearn.exploration.qp_filter import QPFilter, QPResult
from safelearn.lqr import equilibrium_input, input_jacobian, riccati
from safelearn.models.base import DynamicsModel

KINDS = ("extremes", "lqr")


@dataclass(frozen=True)
class BackupRule:
    """Which backups guard the filter and how far ahead they are checked (module docstring).

    Attributes:
        kind: "extremes" (constant box vertices) or "lqr" (a linear feedback about each reference).
        horizon: steps of each backup rollout on the GP mean (>= 1).
        authority: the fraction of the box a backup may use in the check, in (0, 1].
        references: (J, n) reference states of the LQR backups.
        lqr_q: (n,) diagonal of Q; lqr_r: R = lqr_r·I (> 0).
        turn: a rollout is viable once every barrier has passed a local minimum along it (and all are >= 0):
            sound where, under a constant action, the system oscillates conservatively in one position and every
            barrier is monotone in that position (Mountain Car, h = x₁ + 0.8), so that the first local minimum of
            h is the orbit's turning point on the barrier's side, its lowest h (not the pendulum: its h is not
            monotone in θ over the cone).
    """

    kind: str = "extremes"
    horizon: int = 30
    authority: float = 0.9
    references: tuple[tuple[float, ...], ...] = ()
    lqr_q: tuple[float, ...] = ()
    lqr_r: float = 1.0
    turn: bool = False

    def __post_init__(self) -> None:
        if self.kind not in KINDS:
            raise ArgumentError(f"kind={self.kind!r}: must be one of {KINDS}")
        if isinstance(self.horizon, bool) or not isinstance(self.horizon, int) or self.horizon < 1:
            raise ArgumentError(f"horizon={self.horizon!r}: must be an integer >= 1")
        if not 0.0 < self.authority <= 1.0:
            raise ArgumentError(f"authority={self.authority!r}: must lie in (0, 1]")
        if self.kind == "lqr" and (not self.references or not self.lqr_q or not self.lqr_r > 0):
            raise ArgumentError("kind='lqr' needs references (J, n), lqr_q (n,) and lqr_r > 0")

    def check(self, system: ControlAffineEnv) -> None:
        """Raise an ArgumentError if the rule does not fit the system's dimensions."""
        if self.kind == "extremes" and system.m > 4:
            raise ArgumentError(f"kind='extremes' has 2^m backups; m = {system.m} is too many (use 'lqr')")
        if self.kind == "lqr":
            shapes = {len(r) for r in self.references} | {len(self.lqr_q)}
            if shapes != {system.n}:
                raise ArgumentError(f"references and lqr_q need n = {system.n} entries each; got {shapes}")


class BackupCheck(NamedTuple):
    """The backups from b states: (b, J) viable (every barrier >= 0 along the rollout, or a safe end reached) and
    margin (the lowest barrier value along the rollout; -inf where not computable)."""

    viable: Tensor
    margin: Tensor


class Backups:
    """The backup controllers of one system under one (changing) model, and the rule's check (module docstring).

    Args:
        system: the true system's description: integrator, state limits, barriers, task termination, box.
        model: the dynamics belief whose mean the rollouts follow (read at every call).
        rule: the backups and the horizon.
    """

    def __init__(self, system: ControlAffineEnv, model: DynamicsModel, rule: BackupRule) -> None:
        rule.check(system)
        self.system, self.model, self.rule = system, model, rule
        low, high = (torch.as_tensor(v, dtype=torch.float64) for v in (system.action_low, system.action_high))
        self.centre, self.half = (high + low) / 2, (high - low) / 2
        if rule.kind == "extremes":
            signs = torch.tensor(list(itertools.product((-1.0, 1.0), repeat=system.m)), dtype=torch.float64)
            self.vertices = signs  # (J, m) in units of the half-width
        else:
            self.references = torch.tensor(rule.references, dtype=torch.float64)  # (J, n)
            J = len(self.references)
            self.gain = torch.zeros(J, system.m, system.n, dtype=torch.float64)
            self.u_eq = self.centre.expand(J, -1).clone()
            self.P = torch.zeros(J, system.n, system.n, dtype=torch.float64)
            self.level = torch.zeros(J, dtype=torch.float64)  # 0: no ellipsoid
            self.refresh()
        self.last: int | None = None  # the backup viable at the previous check (one state at a time)

    @property
    def count(self) -> int:
        """J, the number of backups."""
        return len(self.vertices) if self.rule.kind == "extremes" else len(self.references)

    @torch.no_grad()
    def refresh(self) -> None:
        """Recompute the LQR gains, equilibria and ellipsoids from the model's current mean (after a refit)."""
        if self.rule.kind != "lqr":
            return
        jet = self.model.jet(self.references)
        for j in range(self.count):
            M = jet.M[j].numpy()
            B = M[:, 1:]
            P = u_eq = None
            if np.isfinite(M).all():
                low, high = (self.centre - self.half).numpy(), (self.centre + self.half).numpy()
                u_eq = equilibrium_input(M, low, high)
                A = jet.J[j].numpy() + input_jacobian(self.model, self.references[j], u_eq)
                P = riccati(A, B, self.rule.lqr_q, self.rule.lqr_r)
            if P is None:  # no stabilising gain: the box's centre, no ellipsoid
                self.gain[j], self.u_eq[j], self.level[j] = 0.0, self.centre, 0.0
                continue
            self.gain[j] = torch.as_tensor(-(B.T @ P) / self.rule.lqr_r)
            self.u_eq[j] = torch.as_tensor(u_eq)
            self.P[j] = torch.as_tensor(P)
            self.level[j] = self._level(j)

    def _level(self, j: int) -> float:
        """c_j: the ellipsoid (x − r)ᵀP(x − r) ≤ c inside the barriers linearised at r (half their distance) and
        inside the unsaturated region of the checked box (min over h_i: (h_i(r)/2)²/(∇h_iᵀP⁻¹∇h_i), over inputs
        k: (authority·w_k − |u_eq,k − centre_k|)²/(K_kP⁻¹K_kᵀ))."""
        r, P_inv = self.references[j][None], torch.linalg.inv(self.P[j])
        h = self.system.barriers.h(r)[0]  # (J_b,)
        grads = torch.stack([b.grad(r)[0] for b in self.system.barriers])  # (J_b, n)
        if bool((h <= 0).any()):
            return 0.0
        bounds = (h / 2) ** 2 / torch.einsum("in,nk,ik->i", grads, P_inv, grads)
        room = self.rule.authority * self.half - (self.u_eq[j] - self.centre).abs()
        K = self.gain[j]
        inputs = room.clamp(min=0) ** 2 / torch.einsum("mn,nk,mk->m", K, P_inv, K).clamp(min=1e-300)
        return float(torch.cat([bounds, inputs]).min())

    def actions(self, x: Tensor, authority: float) -> Tensor:
        """Every backup's action at states x (b, n) with that fraction of the box: (b, J, m)."""
        index = torch.arange(self.count).repeat(len(x))
        return self._act(x.repeat_interleave(self.count, 0), index, authority).view(len(x), self.count, -1)

    def _act(self, z: Tensor, index: Tensor, authority: float) -> Tensor:
        """Backup ``index`` (a,)'s action at z (a, n) with that fraction of the box: (a, m)."""
        lim = authority * self.half
        if self.rule.kind == "extremes":
            return self.centre + lim * self.vertices[index]
        u = self.u_eq[index] + torch.einsum("amn,an->am", self.gain[index], z - self.references[index])
        return torch.clamp(u, self.centre - lim, self.centre + lim)

    def _settled(self, z: Tensor, index: Tensor) -> Tensor:
        """(a,) an LQR rollout's state z (a, n) lies in its backup's ellipsoid (backup ``index`` (a,))."""
        if self.rule.kind != "lqr":
            return torch.zeros(len(z), dtype=torch.bool)
        dz = z - self.references[index]
        return torch.einsum("an,ank,ak->a", dz, self.P[index], dz) <= self.level[index]

    def _ends_safely(self, z: Tensor, h: Tensor, index: Tensor) -> Tensor:
        """(a,) z (a, n) is safe (h (a,)) and ends the rollout: a terminal state of the task, or settled."""
        return (h >= 0) & (self.system.task_terminal(z) | self._settled(z, index))

    @torch.no_grad()
    def check(self, x0: Tensor) -> BackupCheck:
        """Roll every backup out from each state of x0 (b, n) on the model's mean with the checked authority."""
        J = self.count
        z = x0.repeat_interleave(J, 0)  # (b·J, n), row i·J + j: state i under backup j
        index = torch.arange(J).repeat(len(x0))
        margin = _finite(self.system.barriers.min_h(z))
        viable = self._ends_safely(z, margin, index)
        active = (margin >= 0) & ~viable
        each = _finite(self.system.barriers.h(z))  # (b·J, J_b) for the turn rule
        falling, turned = torch.zeros_like(each, dtype=torch.bool), torch.zeros_like(each, dtype=torch.bool)
        for _ in range(self.rule.horizon):
            active &= ~viable.view(-1, J).any(1).repeat_interleave(J)  # a proven state needs nothing more
            if not bool(active.any()):
                break
            nxt = self.predict(z, self._act(z, index, self.rule.authority))
            h_each = _finite(self.system.barriers.h(nxt))
            h = h_each.min(-1).values
            z = torch.where(active[:, None], nxt, z)
            margin = torch.where(active, torch.minimum(margin, h), margin)
            ended = self._ends_safely(nxt, h, index)
            if self.rule.turn:  # every barrier has turned upwards after falling: the orbit's lowest point
                turned |= falling & (h_each > each)
                falling, each = h_each < each, h_each
                ended |= (h >= 0) & turned.all(-1)
            viable |= active & ended
            active &= (h >= 0) & ~ended
        viable |= active  # safe over the whole horizon
        return BackupCheck(viable.view(-1, J), margin.view(-1, J))

    @torch.no_grad()
    def predict(self, x: Tensor, u: Tensor) -> Tensor:
        """x̂' = one integrator step of the model's mean from x (b, n) under u (b, m): (b, n)."""
        ubar = torch.cat([torch.ones(len(x), 1, dtype=x.dtype), u.to(x)], 1)
        return self.system.integrate(x, (self.model.mean(x) @ ubar[:, :, None]).squeeze(-1))[0]


def _finite(h: Tensor) -> Tensor:
    """Barrier values with NaN (a model that cannot be evaluated) as -inf: not safe."""
    return torch.where(torch.isnan(h), -math.inf, h)


class ShieldResult(NamedTuple):
    """One shielded action: u (m,), c_value of (3.7) at u, the status (QPFilter's; a backup override is a
    "fallback") and whether the backup rule overrode the filter's action."""

    u: Tensor
    c_value: float
    status: str
    backup: bool


class Shield:
    """The CBF-QP filter followed by the backup rule (`safelearn.backup`): what `SafetyFilter` applies.

    `filter_batch` has `QPFilter.filter_batch`'s interface, so that `evaluate_policy` can deploy a policy
    behind the same shield (an override is reported there as a fallback).

    Args:
        qp: the CBF-QP filter (its model is the shield's model).
        backups: the backup controllers, or None (the filter alone).
    """

    def __init__(self, qp: QPFilter, backups: Backups | None) -> None:
        self.qp, self.backups = qp, backups
        self.overrides = 0
        self._plans: tuple[Tensor, Tensor] | None = (
            None  # filter_batch's last predicted states and viable backups
        )

    def filter(self, x: Tensor, u_ref: Tensor) -> ShieldResult:
        """x (n,), the agent's action u_ref (m,) -> the applied action (one state of one trajectory: the backup
        viable at the previous call is the one an override follows)."""
        form = self.qp.constraint.form(self.qp.model, self.qp.barriers, x[None])
        result = self.qp.filter(x, u_ref, form)
        if self.backups is None:
            return ShieldResult(result.u, result.c_value, result.status, False)
        check = self.backups.check(self.backups.predict(x[None], result.u[None]))
        if bool(check.viable.any()):
            self.backups.last = int(check.viable[0].nonzero()[0, 0])
            return ShieldResult(result.u, result.c_value, result.status, False)
        index = self.backups.last if self.backups.last is not None else self._best(x[None])[0]
        if index is None:  # no backup could be evaluated: the filter's action stands
            return ShieldResult(result.u, result.c_value, result.status, False)
        u = self.backups.actions(x[None], 1.0)[0, index]
        self.overrides += 1
        c = float(self.qp.constraint.function(form)(u[None])[0])
        return ShieldResult(u, c, "fallback", True)

    def filter_batch(self, x: Tensor, u_ref: Tensor) -> list[QPResult]:
        """`filter` at b states of b trajectories at once: x (b, n), u_ref (b, m) -> b QPResults. An override
        follows the plan verified at the previous call for the predicted state nearest to x (the same trajectory:
        a rollout passes its running states in order), else `_best`."""
        results = self.qp.filter_batch(x, u_ref)
        if self.backups is None:
            return results
        u = torch.stack([r.u for r in results])
        predicted = self.backups.predict(x, u)
        check = self.backups.check(predicted)
        bad = ~check.viable.any(1)
        plans, self._plans = self._plans, (predicted[~bad], check.viable[~bad].int().argmax(1))
        if not bool(bad.any()):
            return results
        rows = bad.nonzero().squeeze(1)
        if plans is not None and len(plans[0]):
            chosen = plans[1][torch.cdist(x[rows], plans[0]).argmin(1)].tolist()
        else:
            chosen = self._best(x[rows])
        form = self.qp.constraint.form(self.qp.model, self.qp.barriers, x[rows])
        for k, (i, j) in enumerate(zip(rows.tolist(), chosen, strict=True)):
            if j is None:
                continue
            u_i = self.backups.actions(x[i][None], 1.0)[0, j]
            c = float(self.qp.constraint.function(form.rows(slice(k, k + 1)))(u_i[None])[0])
            results[i] = QPResult(u_i, c, "fallback")
            self.overrides += 1
        return results

    def reset_plans(self) -> None:
        """Forget the plans of `filter_batch` (a new batch of trajectories starts)."""
        self._plans = None

    def _best(self, x: Tensor) -> list[int | None]:
        """Per state of x (b, n): a backup viable from x itself, else the one that comes closest to safe (None if
        none can be evaluated)."""
        check = self.backups.check(x)
        score = torch.where(check.viable, math.inf, check.margin).max(1)
        return [
            None if v == -math.inf else int(j)
            for v, j in zip(score.values.tolist(), score.indices, strict=True)
        ]
