"""Tests of save_policy / load_policy: a weights-only round trip that reproduces the policy."""

import numpy as np
import pytest
import torch

from safelearn.agents import GaussianActor, RBFFeatures, load_policy, save_policy

DT = torch.float64


def _policy(m: int = 2) -> GaussianActor:
    features = RBFFeatures(n_components=60, gammas=(3.0, 1.0), seed=4)
    features.fit(torch.rand(200, 3, generator=torch.Generator().manual_seed(0), dtype=DT))
    actor = GaussianActor(features, m=m, min_std=1e-3, seed=5)
    with torch.no_grad():  # make it differ from a fresh initialisation
        actor.mean_head.weight.mul_(7.0)
        actor.std_head.bias.fill_(-0.3)
    return actor


def test_round_trip(tmp_path) -> None:
    actor = _policy()
    path = tmp_path / "policy.pt"
    metadata = {
        "env": "pendulum",
        "episode": 12,
        "lam": 0.05,
        "returns": [1.0, 2.5],
        "ok": True,
        "shape": (3, 4),
        "x0": torch.ones(3),
    }
    save_policy(path, actor, actor.features, metadata)
    loaded, features, meta = load_policy(path)
    x = torch.rand(9, 3, generator=torch.Generator().manual_seed(1), dtype=DT)
    assert torch.equal(loaded.mean_action(x), actor.mean_action(x))
    assert torch.equal(loaded(x)[1], actor(x)[1])
    assert loaded.features is features and features.pipeline_ is None
    assert torch.equal(features(x), actor.features(x))
    assert (loaded.m, loaded.min_std) == (2, 1e-3)
    assert {k: v for k, v in meta.items() if k != "x0"} == {k: v for k, v in metadata.items() if k != "x0"}
    assert torch.equal(meta["x0"], metadata["x0"])
    torch.load(path, weights_only=True)  # plain tensors and values only


def test_bad_arguments(tmp_path) -> None:
    actor = _policy()
    other = RBFFeatures(n_components=60, gammas=(3.0, 1.0), seed=4).fit(torch.rand(200, 3, dtype=DT))
    with pytest.raises(ValueError, match="actor's own"):
        save_policy(tmp_path / "p.pt", actor, other)
    with pytest.raises(ValueError, match=r"metadata\['bad'\] is a ndarray"):
        save_policy(tmp_path / "p.pt", actor, actor.features, {"bad": np.zeros(2)})
    with pytest.raises(ValueError, match="keys must be str"):
        save_policy(tmp_path / "p.pt", actor, actor.features, {1: 2})
    with pytest.raises(ValueError, match="GaussianActor"):
        save_policy(tmp_path / "p.pt", actor.features, actor.features)  # type: ignore[arg-type]
    torch.save({"actor": {}}, tmp_path / "not_a_policy.pt")
    with pytest.raises(ValueError, match="not a saved policy"):
        load_policy(tmp_path / "not_a_policy.pt")


def test_a_file_without_kind_loads_as_the_thesis_actor(tmp_path) -> None:
    """The format before affine policies had no "kind": such a file is the thesis's Gaussian actor."""
    actor = _policy()
    path = tmp_path / "policy.pt"
    save_policy(path, actor, actor.features, {"episode": 3})
    state = torch.load(path, weights_only=True)
    del state["kind"]
    torch.save(state, path)
    loaded, _, meta = load_policy(path)
    x = torch.rand(9, 3, generator=torch.Generator().manual_seed(1), dtype=DT)
    assert type(loaded) is GaussianActor and meta == {"episode": 3}
    assert torch.equal(loaded.mean_action(x), actor.mean_action(x)) and torch.equal(loaded(x)[1], actor(x)[1])
