"""The thesis's optimiser behind the seam: the safety-constrained one-step actor-critic (Algorithm 1 with the
surrogate (3.13)) and its Lagrange multiplier.

One `improve` per Algorithm-3 iteration:
- on the true system (Experiment 2): one policy episode with Algorithm 1's update at every step
  (`safelearn.agents.episodes.policy_episode`), its steps and unsafe states counted by the source;
- on the model (Experiment 3): ``rollouts`` rollouts of the stochastic policy from the source's starts, then
  ``epochs`` passes of batched actor-critic steps over them (`safelearn.agents.model_based`).
Afterwards λ is updated (``multiplier="auto"``: projected dual ascent on the iteration's violation rate, the
share of steps with c ≥ 0, against ``violation_budget``; ``"fixed"``: λ stays ``lam``).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

from safelearn.agents.actor_critic import ActorCritic
from safelearn.agents.episodes import policy_episode
from safelearn.agents.lagrange import LagrangeMultiplier
from safelearn.agents.model_based import model_policy_update
from safelearn.agents.networks import GaussianActor, LinearCritic
from safelearn.agents.optimizers.base import PolicyOptimizer
from safelearn.agents.sources import DataSource, LearnedModel, TrueSystem
from safelearn.chance import ChanceConstraint
from safelearn.envs.base import ControlAffineEnv
from safelearn.errors import ArgumentError
from safelearn.seeding import Streams

MULTIPLIERS = ("fixed", "auto")


class ActorCriticOptimizer(PolicyOptimizer):
    """Algorithm 1 + (3.13) as a `PolicyOptimizer` (module docstring).

    Args:
        env: the system.
        streams: the run's random streams (features, weights, sampling noise).
        policy: builds the actor, called as policy(env=env, streams=streams) (`rbf_policy`).
        lam: λ >= 0 of (3.13) (the starting value with ``multiplier="auto"``).
        multiplier: "fixed" or "auto".
        multiplier_lr: dual-ascent step (auto).
        violation_budget: allowed share of steps with c ≥ 0 (auto).
        rollouts: model rollouts per iteration (model source).
        epochs: passes of updates over each iteration's model data (model source).
        actor_lr, critic_lr, gamma, penalty, failed_c, reparameterize: `ActorCritic`.
    """

    def __init__(
        self,
        env: ControlAffineEnv,
        streams: Streams,
        policy: Callable[..., GaussianActor],
        lam: float = 0.0,
        multiplier: str = "fixed",
        multiplier_lr: float = 1.0,
        violation_budget: float = 0.0,
        rollouts: int = 32,
        epochs: int = 1,
        actor_lr: float = 4e-5,
        critic_lr: float = 1e-5,
        gamma: float = 0.99,
        penalty: str = "literal",
        failed_c: float = 100.0,
        reparameterize: bool = False,
    ) -> None:
        super().__init__(policy(env=env, streams=streams))
        if multiplier not in MULTIPLIERS:
            raise ArgumentError(f"multiplier={multiplier!r}: allowed: {', '.join(MULTIPLIERS)}")
        for name, value in (("rollouts", rollouts), ("epochs", epochs)):
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ArgumentError(f"{name}={value!r}: must be an int >= 1")
        critic = LinearCritic(self.policy.features, seed=streams.integer("critic"))
        self.agent = ActorCritic(
            self.policy,
            critic,
            actor_lr=actor_lr,
            critic_lr=critic_lr,
            gamma=gamma,
            penalty=penalty,
            failed_c=failed_c,
            reparameterize=reparameterize,
        )
        self.multiplier = LagrangeMultiplier(
            "auto" if multiplier == "auto" else lam, lr=multiplier_lr, budget=violation_budget, init=lam
        )
        self.rollouts, self.epochs = rollouts, epochs
        self.noise = streams.torch("policy_noise")

    @property
    def lam(self) -> float:
        return self.multiplier.value

    def improve(self, source: DataSource, constraint: ChanceConstraint) -> dict[str, float]:
        if isinstance(source, TrueSystem):
            run = policy_episode(
                source.env,
                self.agent,
                source.belief,
                constraint,
                lam=self.lam,
                horizon=source.horizon,
                generator=self.noise,
                seed=source.reset_seed(),
                shield=source.shield,
            )
            source.record(run.steps, run.unsafe_visits)
            metrics, rate = run.metrics("policy"), run.violations / max(run.steps, 1)
        elif isinstance(source, LearnedModel):
            update = model_policy_update(
                self.agent,
                source,
                constraint,
                source.starts(self.rollouts),
                lam=self.lam,
                generator=self.noise,
                epochs=self.epochs,
            )
            metrics, rate = update.metrics("policy"), update.violation_rate
        else:
            raise ArgumentError(f"source must be a TrueSystem or a LearnedModel; got {type(source).__name__}")
        self.multiplier.update(rate)
        return metrics | {"policy/lam": self.lam}

    def state_dict(self) -> dict[str, Any]:
        return {"agent": self.agent.state_dict(), "lam": self.lam}
