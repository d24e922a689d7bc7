"""The thesis's policy (section 4.3, Table 4.1) built for a system: RBF features fitted on its state box, then a
Gaussian actor on them.

Every policy optimiser improves this policy (its mean head, or all of it), so the learned policies of every
optimiser share one artifact format (`safelearn.agents.save_policy`). A system whose task the RBF actor does not
fit chooses another class in its YAML (`system_policy`: an affine state feedback, `safelearn.agents.affine`).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np

from safelearn.agents.affine import AffineActor
from safelearn.agents.features import RBFFeatures
from safelearn.agents.networks import GaussianActor
from safelearn.envs.base import ControlAffineEnv
from safelearn.errors import ArgumentError
from safelearn.seeding import Streams


def rbf_policy(
    env: ControlAffineEnv,
    streams: Streams,
    low: Sequence[float],
    high: Sequence[float],
    samples: int = 1000,
    n_features: int = 400,
    gammas: Sequence[float] = (5.0, 2.0, 1.0, 0.5),
    min_std: float = 1e-5,
) -> GaussianActor:
    """Features (standard scaler + RBF union, `n_features`) fitted once on `samples` states drawn uniformly from
    the system's box [low, high] ("1000 samples were randomly collected from the environment", 4.3), and a
    Gaussian actor (Table 4.1) on them, seeded from the run's ``features`` and ``actor`` streams."""
    lo, hi = np.asarray(low, dtype=np.float64), np.asarray(high, dtype=np.float64)
    if lo.shape != (env.n,) or hi.shape != (env.n,) or not np.all(lo < hi):
        raise ArgumentError(f"low/high must be two lists of {env.n} numbers with low < high; got {lo}, {hi}")
    if isinstance(samples, bool) or not isinstance(samples, int) or samples < 2:
        raise ArgumentError(f"samples must be an int >= 2; got {samples!r}")
    states = streams.numpy("features").uniform(lo, hi, size=(samples, env.n))
    features = RBFFeatures(n_features, tuple(gammas), seed=streams.integer("features")).fit(states)
    return GaussianActor(features, env.m, min_std=min_std, seed=streams.integer("actor"))


def system_policy(
    env: ControlAffineEnv, streams: Streams, build: Callable[..., GaussianActor | AffineActor]
) -> GaussianActor | AffineActor:
    """The policy class a system's YAML chooses (``geometry.policy``: a partial of `rbf_policy` or
    `safelearn.agents.affine.affine_policy` with its arguments), built for the system."""
    if not callable(build):
        raise ArgumentError(
            f"build must be a policy builder (a partial of rbf_policy or affine_policy); got {build!r}"
        )
    return build(env=env, streams=streams)
