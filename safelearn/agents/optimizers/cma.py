"""Episodic policy search with CMA-ES (pycma) over the mean of the system's policy, constraint first.

Search space θ (the policy's `theta`): for the thesis's actor θ = [vec W_μ, b_μ] ∈ R^{m(D+1)}, its mean
μ(x) = W_μ φ(x) + b_μ on the D = 400 RBF features of Table 4.1; for an affine policy (`safelearn.agents.affine`)
θ = [vec K, b, vec W] of μ(x) = b + K(x − x_ref) [+ W φ(x)], initialised on the first search from the GP
(an LQR of its linearised mean). The policy then acts with μ; its σ is left as it is. Per generation CMA-ES proposes
``popsize`` candidates; each is rolled out from the same ``starts`` start states drawn by the source, all
popsize·starts rollouts in one batch (on the model: the posterior mean, or draws with ``task.rollout=sample``;
on the true system every step is counted as data). A candidate's

    objective  J = mean over starts of [ Σ_t r_t + w·(max_t x_t[i] − x_0[i]) ]

is its return plus an optional progress shaping of weight w on the state coordinate i (declared by the
system, `geometry.policy_search.progress`: on Mountain Car the reward arrives only at the goal, and without it
standing still is the best safe policy), and its violation V, by ``constraint``:

    "chance": c_j(x_t, u_t) < 0 (3.7) under the source's belief at every step,  V = Σ_t Σ_j max(c_j,t, 0)
    "state":  h_j(x_{t+1}) ≥ margin_j at every step,                     V = Σ_t Σ_j max(margin_j − h_j(x_{t+1}), 0)

over every barrier j of the system's set (the joint chance constraint of `safelearn.chance`; one margin for every
barrier, or one per barrier).

A non-finite c counts as c = ``failed_c`` and a failed rollout as V = ∞ (fail safe). Both rest on the model's
rollouts: where they leave the GP's data its mean is the prior mean (ẋ = 0 by default), so the search also
reports the share of the chosen policy's model steps beyond the data, ``policy/beyond_data`` (states where the
posterior keeps more than ``BEYOND`` of the prior's variance, `MatrixVariateGP.prior_share`; not reported on the
true system, for rollouts of draws of F or for a belief without it). With ``trust`` (off by default) the search
keeps its rollouts there: a model step at a state whose prior share exceeds ``trust`` breaks the constraint, and
the excess joins V. Ranking (lexicographic,
no multiplier to tune): the feasible candidates (no violation from any start) first, by J; then the infeasible
ones by V. CMA-ES is told the ranks.

Warm start: the CMA-ES state (mean, step size, covariance) carries over from one search to the next. The
search runs on iterations 1, 1 + w, 1 + 2w, ... (w = ``warm_every``; the others leave the policy as it is, so a
long outer loop keeps the search's cost bounded): it evaluates the current policy (the incumbent) on this
iteration's source and starts, runs ``generations`` generations (iteration 1) or ``warm_generations`` (later),
and sets the policy to the best by the same ranking among the incumbent and every candidate evaluated, so the
policy never gets worse on the current belief and starts. One row per generation goes to `history`.

Restarts: where every candidate scores about alike (on Mountain Car, policies that rock the car at the bottom of
the valley: all feasible, none making progress), the ranks are noise and CMA-ES wanders. A search whose best
candidate has not improved for ``patience`` generations starts again from the incumbent with a fresh random
stream and σ₀, within the same generation budget (None: never); the next warm start continues the search
that found the best candidate.
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable
from typing import Any, NamedTuple

import cma
import numpy as np
import torch
from torch import Tensor
from tqdm import tqdm

from safelearn.agents.networks import GaussianActor
from safelearn.agents.optimizers.base import PolicyOptimizer
from safelearn.agents.sources import DataSource
from safelearn.chance import ChanceConstraint
from safelearn.envs.base import ControlAffineEnv
from safelearn.errors import ArgumentError
from safelearn.models.rollout import Rollout
from safelearn.seeding import Streams

CONSTRAINTS = ("chance", "state")
BEYOND = 0.5  # a state keeping more than half of the prior's variance is beyond the GP's data


class Scores(NamedTuple):
    """Per candidate (P,): objective J, violation V, feasible, mean return, share of starts reaching a goal state,
    mean steps, mean unsafe states per rollout (on the source)."""

    objective: Tensor
    violation: Tensor
    feasible: Tensor
    ret: Tensor
    goal: Tensor
    steps: Tensor
    unsafe: Tensor

    def key(self, i: int) -> tuple[int, float]:
        """The lexicographic rank key of candidate i, smaller is better: feasible by J, then infeasible by V."""
        if bool(self.feasible[i]):
            return (0, -float(self.objective[i]))
        return (1, float(self.violation[i]))

    def order(self) -> list[int]:
        """Candidate indices, best first."""
        return sorted(range(len(self.objective)), key=self.key)

    def pick(self, i: int) -> Scores:
        """Candidate i alone."""
        return Scores(*(v[i : i + 1] for v in self))


def _check(integers: dict[str, tuple[Any, int]], numbers: dict[str, tuple[Any, bool]]) -> None:
    """Raise an ArgumentError naming the first integer below its bound (name -> (value, low)) or number that is
    not finite, negative, or zero where it must be positive (name -> (value, positive))."""
    for name, (value, low) in integers.items():
        if isinstance(value, bool) or not isinstance(value, int) or value < low:
            raise ArgumentError(f"{name}={value!r}: must be an int >= {low}")
    for name, (value, positive) in numbers.items():
        ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
        if not (ok and (value > 0 if positive else value >= 0)):
            raise ArgumentError(f"{name}={value!r}: must be a finite number {'> 0' if positive else '>= 0'}")


def _prior_share(source: DataSource) -> Callable[[Tensor], Tensor] | None:
    """The belief's `MatrixVariateGP.prior_share` on a model source; None on the true system or without one."""
    return None if source.true_system else getattr(source.belief, "prior_share", None)


def _kept_share(source: DataSource, roll: Rollout) -> Tensor:
    """(T, b) the prior share at each state of ``roll`` an action was taken at, 0 after the rollout ended."""
    kept = torch.zeros(roll.alive.shape, dtype=torch.float64)
    kept[roll.alive] = _prior_share(source)(roll.states[:-1][roll.alive])
    return kept


def _margins(margin: float | list[float], J: int) -> list[float]:
    """The state margin of each of J barriers: one number for all, or one per barrier."""
    margins = list(margin) if isinstance(margin, list | tuple) else [margin]
    if len(margins) not in (1, J):
        raise ArgumentError(f"margin={margin!r}: one number, or one per barrier ({J})")
    return margins * (J // len(margins))


class CMAPolicySearch(PolicyOptimizer):
    """CMA-ES over the actor's mean weights, constraint first (module docstring).

    Args:
        env: the system.
        streams: the run's random streams (the policy's features and weights, the search).
        policy: builds the actor, called as policy(env=env, streams=streams) (`rbf_policy`).
        popsize: candidates per generation (λ of CMA-ES).
        sigma0: initial step size.
        generations: generations of the first `improve`.
        warm_generations: generations of a later `improve` (warm-started) ...
        warm_every: ... on iterations 1 + k·warm_every; the iterations between leave the policy as it is.
        starts: start states per candidate, drawn by the source each `improve` ...
        corners: ... after the 2ⁿ corners of the system's start box (the extreme starts), if True.
        horizon: steps per search rollout (None: the source's horizon; at most that).
        constraint: "chance" (3.7) or "state" (h ≥ margin).
        margin: the state margin of "state" (units of h): one number, or one per barrier of the system's set.
        progress_index: the state coordinate i of the progress shaping (None: no shaping).
        progress_weight: its weight w >= 0.
        failed_c: the value a non-finite c counts as (> 0).
        patience: generations without a better candidate before a restart (None: no restarts).
        trust: keep the model's rollouts where it has data: a model step at a state whose prior share
            (`MatrixVariateGP.prior_share`) exceeds ``trust`` in (0, 1] breaks the constraint, its excess added to
            the violation (None: off; ignored on the true system and for a belief without a prior share).
    """

    def __init__(
        self,
        env: ControlAffineEnv,
        streams: Streams,
        policy: Callable[..., GaussianActor],
        popsize: int = 21,
        sigma0: float = 0.5,
        generations: int = 30,
        warm_generations: int = 5,
        warm_every: int = 1,
        starts: int = 12,
        corners: bool = False,
        horizon: int | None = None,
        constraint: str = "chance",
        margin: float | list[float] = 0.0,
        progress_index: int | None = None,
        progress_weight: float = 0.0,
        failed_c: float = 100.0,
        patience: int | None = None,
        trust: float | None = None,
    ) -> None:
        super().__init__(policy(env=env, streams=streams))
        integers = {"popsize": (popsize, 2), "generations": (generations, 0), "starts": (starts, 1)}
        integers |= {"warm_generations": (warm_generations, 0), "warm_every": (warm_every, 1)}
        integers |= {
            "horizon": (1 if horizon is None else horizon, 1),
            "patience": (1 if patience is None else patience, 1),
        }
        margins = _margins(margin, len(env.barriers))
        numbers = {
            "sigma0": (sigma0, True),
            "progress_weight": (progress_weight, False),
            "failed_c": (failed_c, True),
        }
        _check(integers, numbers | {f"margin[{j}]": (v, False) for j, v in enumerate(margins)})
        if constraint not in CONSTRAINTS:
            raise ArgumentError(f"constraint={constraint!r}: allowed: {', '.join(CONSTRAINTS)}")
        ok = isinstance(trust, int | float) and not isinstance(trust, bool) and 0 < trust <= 1
        if trust is not None and not ok:
            raise ArgumentError(f"trust={trust!r}: must be None or a number in (0, 1]")
        if progress_index is not None and not 0 <= progress_index < env.n:
            raise ArgumentError(f"progress_index={progress_index!r}: must be None or in [0, {env.n})")
        self.env = env
        self.popsize, self.sigma0 = popsize, float(sigma0)
        self.generations, self.warm_generations, self.warm_every = generations, warm_generations, warm_every
        self.n_starts, self.horizon = starts, horizon
        self.corners = env.start_grid([2] * env.n) if corners else None  # (2ⁿ, n)
        self.constraint, self.failed_c = constraint, float(failed_c)
        self.margin = torch.tensor(margins, dtype=torch.float64)  # (J,) one per barrier
        self.progress_index, self.progress_weight = progress_index, float(progress_weight)
        self.patience, self.trust = patience, None if trust is None else float(trust)
        self._streams = streams
        self._es: cma.CMAEvolutionStrategy | None = None
        self._iteration = 0
        self._searches = 0  # CMA-ES instances started in this run: the first and every restart

    # ---------------------------------------------------------------------------------------------- search
    def improve(self, source: DataSource, constraint: ChanceConstraint) -> dict[str, float]:
        start, cpu = time.perf_counter(), time.process_time()
        self._iteration += 1
        if (self._iteration - 1) % self.warm_every:  # off the schedule: the policy stays as it is
            return {"search/generations": 0.0}
        x0 = source.starts(self.n_starts)
        x0 = x0 if self.corners is None else torch.cat([self.corners, x0])
        initialised = self.policy.initialise(
            source.belief
        )  # an affine policy's LQR start, on the first search
        incumbent = self.theta()
        if self._es is None:
            self._es = self._fresh(incumbent)
        best_theta, best = incumbent, self._scores(source, constraint, incumbent[None], x0)
        best_es, evaluations, stale, restarts = self._es, 1, 0, 0
        budget = self.generations if self._iteration == 1 else self.warm_generations
        generations = tqdm(
            range(budget), desc=f"CMA-ES, iteration {self._iteration}", unit="generation", leave=False
        )
        for generation in generations:  # a bar per search: generations cost alike, so its ETA holds
            candidates = self._es.ask()
            thetas = torch.as_tensor(np.stack(candidates), dtype=torch.float64)
            scores = self._scores(source, constraint, thetas, x0)
            order = scores.order()
            ranks = np.empty(len(order))
            ranks[order] = np.arange(len(order))
            self._es.tell(candidates, ranks.tolist())
            evaluations += len(candidates)
            top, stale = order[0], stale + 1
            if scores.key(top) < best.key(0):
                best_theta, best, best_es, stale = thetas[top], scores.pick(top), self._es, 0
            self.history.append(self._row(scores))
            if self.patience is not None and stale >= self.patience and generation + 1 < budget:
                self._es, stale, restarts = self._fresh(incumbent), 0, restarts + 1
        self._es = best_es  # the next warm start continues the search that found the policy
        self.set_theta(best_theta)
        return (
            {
                "policy/return": float(best.ret[0]),
                "policy/objective": float(best.objective[0]),
                "policy/violation": float(best.violation[0]),
                "policy/feasible": float(best.feasible[0]),
                "policy/goal": float(best.goal[0]),
                "policy/steps": float(best.steps[0]),
                "policy/unsafe_visits": float(best.unsafe[0]),
                "search/generations": float(budget),
                "search/evaluations": float(evaluations),
                "search/restarts": float(restarts),
                "search/sigma": float(self._es.sigma),
                "time/search": time.perf_counter() - start,
                "time/search_cpu": time.process_time() - cpu,
            }
            | initialised
            | self._beyond_data(source, best_theta, x0)
        )

    @torch.no_grad()
    def _beyond_data(self, source: DataSource, theta: Tensor, x0: Tensor) -> dict[str, float]:
        """``policy/beyond_data``: the share of the steps of θ's rollouts from x0 at states beyond the belief's
        data (module docstring); {} where it has no meaning."""
        if _prior_share(source) is None or getattr(source, "mode", "mean") != "mean":
            return {}  # a rollout of draws would take from the run's stream of them

        def policy(x: Tensor, rows: Tensor) -> Tensor:
            return self.policy.population_mean(theta[None], x, torch.zeros_like(rows))

        roll = source.rollout(policy, x0, indexed=True, horizon=self.horizon)
        if not bool(roll.alive.any()):
            return {}
        kept = _kept_share(source, roll)[roll.alive]
        return {"policy/beyond_data": float((kept > BEYOND).double().mean())}

    def _fresh(self, theta: Tensor) -> cma.CMAEvolutionStrategy:
        """A new CMA-ES at θ with step size σ₀: the run's first draws from the search stream, its k-th restart
        from the stream's k-th child."""
        k, self._searches = self._searches, self._searches + 1
        seed = self._streams.integer("search", k if k else None) or 1  # pycma draws a random seed for 0
        options = {"popsize": self.popsize, "seed": seed, "verbose": -9, "verb_log": 0}
        return cma.CMAEvolutionStrategy(theta.numpy(), self.sigma0, options)

    def _row(self, scores: Scores) -> dict[str, float]:
        feasible = scores.feasible
        best_j = float(scores.objective[feasible].max()) if bool(feasible.any()) else math.nan
        best_r = float(scores.ret[feasible].max()) if bool(feasible.any()) else math.nan
        return {
            "iteration": float(self._iteration),
            "step": float(len(self.history) + 1),
            "search/best_feasible_objective": best_j,
            "search/best_feasible_return": best_r,
            "search/feasible_share": float(feasible.double().mean()),
            "search/least_violation": float(scores.violation.min()),
            "search/sigma": float(self._es.sigma),
        }

    # ----------------------------------------------------------------------------------------- evaluation
    @torch.no_grad()
    def _scores(self, source: DataSource, constraint: ChanceConstraint, thetas: Tensor, x0: Tensor) -> Scores:
        """Roll every candidate (P, d) out from every start (S, n) in one batch and score it."""
        P, S = thetas.shape[0], x0.shape[0]
        candidate = torch.arange(P).repeat_interleave(S)  # row r of the batch follows candidate r // S

        def policy(x: Tensor, rows: Tensor) -> Tensor:
            return self.policy.population_mean(thetas, x, candidate[rows])

        starts = x0.repeat(P, 1)
        roll = source.rollout(policy, starts, indexed=True, horizon=self.horizon)
        objective, violation, feasible, ret, goal, steps, unsafe = (
            v.view(P, S) for v in self._row_scores(source, constraint, roll, starts)
        )
        return Scores(
            objective.mean(1),
            violation.sum(1),
            feasible.all(1),
            ret.mean(1),
            goal.double().mean(1),
            steps.double().mean(1),
            unsafe.double().mean(1),
        )

    def _row_scores(
        self, source: DataSource, constraint: ChanceConstraint, roll: Rollout, x0: Tensor
    ) -> tuple[Tensor, ...]:
        """Per rollout (b,): objective, violation, feasible, return, goal, steps, unsafe states."""
        env, alive = self.env, roll.alive  # (T, b)
        T, b = alive.shape
        valid = torch.cat([torch.ones_like(alive[:1]), alive], 0)  # (T+1, b) states[t] reached
        ret = (roll.rewards * alive).sum(0)
        objective = ret.clone()
        if self.progress_index is not None and self.progress_weight > 0:
            coordinate = torch.where(valid, roll.states[..., self.progress_index], -torch.inf)
            objective += self.progress_weight * (coordinate.max(0).values - x0[:, self.progress_index])
        each = env.barriers.h(roll.states[1:].reshape(-1, env.n)).reshape(T, b, -1)  # (T, b, J)
        h = each[..., 0] if each.shape[-1] == 1 else each.min(-1).values
        if self.constraint == "state":
            gap = self.margin - each  # (T, b, J)
            excess = torch.where(alive, gap.clamp_min(0.0).sum(-1), 0.0)
            broken = alive & (gap > 0).any(-1)
        else:
            c = torch.zeros(T, b, each.shape[-1], dtype=torch.float64)
            c[alive] = constraint.values_each(
                source.belief, env.barriers, roll.states[:-1][alive], roll.actions[alive]
            )
            c = torch.where(torch.isfinite(c), c, self.failed_c)
            excess = torch.where(alive, c.clamp_min(0.0).sum(-1), 0.0)
            broken = alive & (c >= 0).any(-1)
        if self.trust is not None and _prior_share(source) is not None:
            kept = _kept_share(source, roll)
            excess = excess + torch.where(alive, (kept - self.trust).clamp_min(0.0), 0.0)
            broken = broken | (alive & (kept > self.trust))
        violation = torch.where(roll.failed, torch.inf, excess.sum(0))
        feasible = ~broken.any(0) & ~roll.failed
        goal = (env.goal(roll.states[1:].reshape(-1, env.n)).reshape(T, b) & alive).any(0)
        unsafe = ((h < 0) & alive).sum(0)
        return objective, violation, feasible, ret, goal, alive.sum(0), unsafe

    # ------------------------------------------------------------------------------------------ weights
    def theta(self) -> Tensor:
        """θ, the policy's searched weights (the mean head of the thesis's actor; K, b, W of an affine one)."""
        return self.policy.theta()

    def set_theta(self, theta: Tensor) -> None:
        """Write θ into the policy."""
        self.policy.set_theta(theta)

    def state_dict(self) -> dict[str, Any]:
        return {"policy": self.policy.state_dict(), "iteration": self._iteration}
