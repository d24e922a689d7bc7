"""Named random streams of one run, all spawned from one ``numpy.random.SeedSequence(seed)``.

Every consumer of randomness in a run (the seed data, the pair set, the explorer, the exploration starts and
resets, the policy's features, weights and sampling noise, the model rollouts, a policy search) draws from its
own stream, named here once. A stream is ``SeedSequence(seed, spawn_key=(index,))`` with the name's fixed
index, and an episode's stream adds the episode to the key, ``spawn_key=(index, episode)``: different names
or episodes never share a seed (ad hoc offsets such as ``seed*1000 + e`` and ``seed + 1000 + e`` collide),
and adding a stream does not move the others.
"""

from __future__ import annotations

import numpy as np
import torch

from safelearn.errors import ArgumentError

STREAMS = (
    "seed_data",  # the safely gathered prior data set the GP starts from
    "pairs",  # Experiment 1's fixed verification set
    "explorer",  # the explorer's own noise (random actions, UCB candidates, policy samples)
    "explore_start",  # where each safe-exploration episode (re)starts
    "explore_reset",  # the env reset of each exploration episode (per episode)
    "policy_reset",  # the env reset of each policy episode on the true system (per episode)
    "features",  # the states the policy's RBF feature map is fitted on, and its random features
    "actor",  # the actor's initial weights
    "critic",  # the critic's initial weights
    "policy_noise",  # the Gaussian policy's sampling noise while it learns
    "rollout_starts",  # the start states of model rollouts
    "model_samples",  # matrix-normal draws of F in sampled model rollouts
    "search",  # a policy search's own randomness (e.g. CMA-ES)
    "episode",  # the env reset of a plain rollout episode (per episode)
)


class Streams:
    """The named streams of a run with seed ``seed`` (module docstring).

    Args:
        seed: the run's seed, an int >= 0.
    """

    def __init__(self, seed: int) -> None:
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise ArgumentError(f"seed must be an int >= 0; got {seed!r}")
        self.seed = int(seed)

    def sequence(self, name: str, episode: int | None = None) -> np.random.SeedSequence:
        """The SeedSequence of stream ``name`` (of one ``episode`` of it, if given)."""
        if name not in STREAMS:
            raise ArgumentError(f"unknown random stream {name!r}; the streams are: {', '.join(STREAMS)}")
        key = (STREAMS.index(name),) if episode is None else (STREAMS.index(name), int(episode))
        return np.random.SeedSequence(self.seed, spawn_key=key)

    def integer(self, name: str, episode: int | None = None) -> int:
        """A 31-bit integer seed from the stream (for APIs that take an int: env.reset, scikit-learn)."""
        return int(self.sequence(name, episode).generate_state(1, np.uint32)[0] >> 1)

    def numpy(self, name: str, episode: int | None = None) -> np.random.Generator:
        """A numpy Generator on the stream."""
        return np.random.default_rng(self.sequence(name, episode))

    def torch(self, name: str, episode: int | None = None) -> torch.Generator:
        """A torch Generator (CPU) seeded from the stream."""
        state = self.sequence(name, episode).generate_state(2, np.uint32)
        return torch.Generator().manual_seed(int(state[0]) << 32 | int(state[1]))

    def __repr__(self) -> str:
        return f"Streams(seed={self.seed})"
