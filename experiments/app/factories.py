"""Config glue: build models and explorers for an environment from their YAML arguments.

Each group file of conf/model and conf/explorer names one of these as a partial ``_target_``;
the runner calls it with the objects built before it (the environment, the model, the thesis knobs and the seed).
A factory that hands its keyword arguments on to a class declares so (`forwarding`): its signature is then what
it accepts, so that the runner checks a config key against it before the call.
"""

from __future__ import annotations

import inspect
from collections.abc import Callable, Collection
from typing import Any, TypeVar

from safelearn.agents.optimizers.base import PolicyOptimizer
from safelearn.agents.policy_explorer import PolicyExplorer
from safelearn.chance import ChanceConstraint
from safelearn.envs.base import ControlAffineEnv
from safelearn.errors import ArgumentError
from safelearn.exploration.base import Explorer
from safelearn.exploration.qp_filter import QPFilter
from safelearn.exploration.random_action import RandomExplorer
from safelearn.exploration.ucb import UCBExplorer
from safelearn.models.base import DynamicsModel
from safelearn.models.mvgp import MatrixVariateGP
from safelearn.models.oracle import OracleModel

F = TypeVar("F", bound=Callable[..., Any])


def forwarding(target: Callable[..., Any], filled: Collection[str]) -> Callable[[F], F]:
    """Give a factory that passes ``**kwargs`` on to ``target`` the signature of what it accepts: its own
    parameters, then ``target``'s keyword parameters but those it fills in itself (``filled``)."""

    def decorate(factory: F) -> F:
        own = inspect.signature(factory)
        mine = [p for p in own.parameters.values() if p.kind is not p.VAR_KEYWORD]
        skip = {p.name for p in mine} | set(filled)
        passed = [
            p.replace(kind=p.KEYWORD_ONLY)
            for p in inspect.signature(target).parameters.values()
            if p.name not in skip and p.kind not in (p.VAR_POSITIONAL, p.VAR_KEYWORD)
        ]
        factory.__signature__ = own.replace(parameters=[*mine, *passed])  # type: ignore[attr-defined]
        return factory

    return decorate


@forwarding(MatrixVariateGP, filled=("n", "m"))
def mvgp(env: ControlAffineEnv, **kwargs: Any) -> MatrixVariateGP:
    """An untrained matrix variate GP with a zero prior mean, sized for ``env``."""
    return MatrixVariateGP(env.n, env.m, **kwargs)


def oracle(env: ControlAffineEnv) -> OracleModel:
    """The true dynamics of ``env`` with zero covariance."""
    return OracleModel(env)


def random_explorer(
    env: ControlAffineEnv,
    model: DynamicsModel,
    constraint: ChanceConstraint,
    seed: int,
    optimizer: PolicyOptimizer | None = None,
    hold: int = 1,
) -> RandomExplorer:
    """Uniform actions in the box, each held for ``hold`` steps."""
    return RandomExplorer(env.action_low, env.action_high, seed=seed, hold=hold)


@forwarding(UCBExplorer, filled=("model", "low", "high", "barriers"))
def ucb(
    env: ControlAffineEnv,
    model: DynamicsModel,
    constraint: ChanceConstraint,
    seed: int,
    optimizer: PolicyOptimizer | None = None,
    **kwargs: Any,
) -> UCBExplorer:
    """Upper-confidence-bound action selection (3.15)-(3.16), verified afterwards by the loop."""
    return UCBExplorer(
        model,
        env.action_low,
        env.action_high,
        seed=seed,
        barriers=env.barriers,
        constraint=constraint,
        **kwargs,
    )


@forwarding(QPFilter, filled=("model", "barriers", "low", "high"))
def qp_filter(
    env: ControlAffineEnv,
    model: DynamicsModel,
    constraint: ChanceConstraint,
    seed: int,
    base: Any,
    optimizer: PolicyOptimizer | None = None,
    **kwargs: Any,
) -> QPFilter:
    """The CBF-QP safety filter (3.17) around a base explorer (itself a partial factory of this module)."""
    inner: Explorer = base(env=env, model=model, constraint=constraint, seed=seed, optimizer=optimizer)
    return QPFilter(model, env.barriers, env.action_low, env.action_high, constraint, base=inner, **kwargs)


def policy_explorer(
    env: ControlAffineEnv,
    model: DynamicsModel,
    constraint: ChanceConstraint,
    seed: int,
    optimizer: PolicyOptimizer | None = None,
) -> PolicyExplorer:
    """Samples of the current policy as proposals (needs a policy optimiser)."""
    if optimizer is None:
        raise ArgumentError("explorer=policy proposes the policy's actions and needs an optimizer (not none)")
    return PolicyExplorer(optimizer.policy, env.action_low, env.action_high, seed=seed)
