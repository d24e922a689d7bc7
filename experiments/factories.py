"""Config glue: build models, explorers and policy optimisers for an environment from their YAML arguments.

Each group file of conf/model, conf/explorer and conf/optimizer names one of these as a partial ``_target_``;
the runner calls it with the objects built before it (the environment, the model, the thesis knobs and the seed).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from safelearn.agents import ActorCritic, GaussianActor, LinearCritic, RBFFeatures
from safelearn.envs.base import ControlAffineEnv
from safelearn.exploration.base import Explorer
from safelearn.exploration.policy import PolicyExplorer
from safelearn.exploration.qp_filter import QPFilter
from safelearn.exploration.random_action import RandomExplorer
from safelearn.exploration.ucb import UCBExplorer
from safelearn.models.base import DynamicsModel
from safelearn.models.mvgp import MatrixVariateGP
from safelearn.models.oracle import OracleModel


def mvgp(env: ControlAffineEnv, **kwargs: Any) -> MatrixVariateGP:
    """An untrained matrix variate GP with a zero prior mean, sized for ``env``."""
    return MatrixVariateGP(env.n, env.m, **kwargs)


def oracle(env: ControlAffineEnv) -> OracleModel:
    """The true dynamics of ``env`` with zero covariance."""
    return OracleModel(env)


def random_explorer(
    env: ControlAffineEnv,
    model: DynamicsModel,
    p: float,
    zeta: float,
    bound: str,
    seed: int,
    optimizer: ActorCritic | None = None,
    hold: int = 1,
) -> RandomExplorer:
    """Uniform actions in the box, each held for ``hold`` steps."""
    return RandomExplorer(env.action_low, env.action_high, seed=seed, hold=hold)


def ucb(
    env: ControlAffineEnv,
    model: DynamicsModel,
    p: float,
    zeta: float,
    bound: str,
    seed: int,
    optimizer: ActorCritic | None = None,
    **kwargs: Any,
) -> UCBExplorer:
    """Upper-confidence-bound action selection (3.15)-(3.16), verified afterwards by the loop."""
    return UCBExplorer(
        model,
        env.action_low,
        env.action_high,
        seed=seed,
        barrier=env.barrier,
        p=p,
        zeta=zeta,
        bound=bound,
        **kwargs,
    )


def qp_filter(
    env: ControlAffineEnv,
    model: DynamicsModel,
    p: float,
    zeta: float,
    bound: str,
    seed: int,
    base: Any,
    optimizer: ActorCritic | None = None,
    **kwargs: Any,
) -> QPFilter:
    """The CBF-QP safety filter (3.17) around a base explorer (itself a partial factory of this module)."""
    inner: Explorer = base(env=env, model=model, p=p, zeta=zeta, bound=bound, seed=seed, optimizer=optimizer)
    return QPFilter(
        model, env.barrier, env.action_low, env.action_high, p=p, zeta=zeta, bound=bound, base=inner, **kwargs
    )


def policy_explorer(
    env: ControlAffineEnv,
    model: DynamicsModel,
    p: float,
    zeta: float,
    bound: str,
    seed: int,
    optimizer: ActorCritic | None = None,
) -> PolicyExplorer:
    """Samples of the current policy as proposals (needs optimizer=actor_critic)."""
    if optimizer is None:
        raise ValueError("explorer=policy proposes the policy's actions and needs optimizer=actor_critic")
    return PolicyExplorer(optimizer.actor, env.action_low, env.action_high, seed=seed)


def actor_critic(
    env: ControlAffineEnv,
    seed: int,
    feature_low: list[float],
    feature_high: list[float],
    feature_samples: int = 1000,
    n_features: int = 400,
    gammas: tuple[float, ...] = (5.0, 2.0, 1.0, 0.5),
    actor_lr: float = 4e-5,
    critic_lr: float = 1e-5,
    gamma: float = 0.99,
    penalty: str = "literal",
    reparameterize: bool = False,
    failed_c: float = 100.0,
) -> ActorCritic:
    """Thesis 4.3: features (scaler + RBF union) fitted once on ``feature_samples`` states drawn uniformly from the
    system's box [feature_low, feature_high], a Gaussian actor (Table 4.1) and a linear critic (Table 4.2)."""
    low, high = np.asarray(feature_low, dtype=np.float64), np.asarray(feature_high, dtype=np.float64)
    if low.shape != (env.n,) or high.shape != (env.n,) or not np.all(low < high):
        raise ValueError(
            f"feature_low/high must be two lists of {env.n} numbers with low < high; got {low}, {high}"
        )
    if not isinstance(feature_samples, int) or feature_samples < 2:
        raise ValueError(f"feature_samples must be an int >= 2; got {feature_samples!r}")
    states = np.random.default_rng(seed).uniform(low, high, size=(feature_samples, env.n))
    features = RBFFeatures(n_components=n_features, gammas=tuple(gammas), seed=seed).fit(states)
    actor = GaussianActor(features, env.m, seed=seed)
    critic = LinearCritic(features, seed=seed + 1)
    return ActorCritic(
        actor,
        critic,
        actor_lr=actor_lr,
        critic_lr=critic_lr,
        gamma=gamma,
        penalty=penalty,
        reparameterize=reparameterize,
        failed_c=failed_c,
    )
