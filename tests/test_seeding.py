"""The run's named random streams: one SeedSequence per run, no two names or episodes sharing a seed."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from safelearn.seeding import STREAMS, Streams


def test_streams_are_deterministic_and_distinct_by_name_and_episode():
    a, b = Streams(1), Streams(1)
    assert a.integer("seed_data") == b.integer("seed_data")
    assert np.array_equal(a.numpy("explorer").random(4), b.numpy("explorer").random(4))
    assert torch.equal(
        torch.rand(3, generator=a.torch("policy_noise")), torch.rand(3, generator=b.torch("policy_noise"))
    )
    seeds = {(name, e): Streams(1).integer(name, e) for name in STREAMS for e in (None, *range(1, 20))}
    assert len(set(seeds.values())) == len(seeds)  # every (name, episode) has its own seed
    assert Streams(2).integer("seed_data") != Streams(1).integer("seed_data")


def test_the_offsets_that_collided_do_not():
    """seed*1000 + e (policy episodes) and seed + 1000 + e (exploration) gave policy episode e+1 and exploration
    episode e the same reset seed at seed = 1; the streams do not."""
    s = Streams(1)
    assert all(s.integer("policy_reset", e + 1) != s.integer("explore_reset", e) for e in range(200))


def test_an_unknown_stream_or_seed_is_refused():
    with pytest.raises(ValueError, match="unknown random stream 'polcy'"):
        Streams(0).numpy("polcy")
    with pytest.raises(ValueError, match="seed"):
        Streams(-1)
