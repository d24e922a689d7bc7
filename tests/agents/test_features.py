"""Tests of RBFFeatures: equal to scikit-learn's pipeline, the RBF kernel it approximates, its lifecycle."""

import numpy as np
import pytest
import torch

from safelearn.agents.features import RBFFeatures
from safelearn.envs import MountainCarEnv

DT = torch.float64


def _states(n_samples: int = 1000, n: int = 2, seed: int = 0) -> torch.Tensor:
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(n_samples, n, generator=gen, dtype=DT) * torch.linspace(0.05, 1.0, n, dtype=DT)


def _mountain_car_states(n_samples: int, seed: int) -> torch.Tensor:
    """States drawn uniformly from Mountain Car's observation box, as the thesis fits its scaler."""
    space = MountainCarEnv().observation_space
    rng = np.random.default_rng(seed)
    return torch.as_tensor(rng.uniform(space.low, space.high, size=(n_samples, 2)))


@pytest.mark.parametrize("n", [1, 2, 3])
def test_torch_transform_equals_sklearn(n: int) -> None:
    features = RBFFeatures().fit(_states(n=n))
    x = 3.0 * _states(500, n, seed=1)  # also outside the fitted range
    expected = features.pipeline_.transform(x.numpy())
    assert expected.shape == (500, 400)
    assert torch.allclose(features(x), torch.as_tensor(expected), rtol=0.0, atol=1e-10)


def test_mountain_car_features_equal_sklearn() -> None:
    features = RBFFeatures(n_components=400, gammas=(5.0, 2.0, 1.0, 0.5), seed=3).fit(
        _mountain_car_states(1000, 0)
    )
    x = _mountain_car_states(64, 1)
    out = features(x)
    assert out.shape == (64, 400) and out.dtype == DT
    assert torch.allclose(out, torch.as_tensor(features.pipeline_.transform(x.numpy())), rtol=0.0, atol=1e-10)


def test_features_approximate_the_rbf_kernel() -> None:
    """Independent of sklearn: φ(x)·φ(x') → exp(−γ‖z − z'‖²) for many features (Rahimi & Recht)."""
    X = _states(2000, 2)
    gamma = 0.7
    features = RBFFeatures(n_components=40_000, gammas=(gamma,), seed=0).fit(X)
    x = _states(20, 2, seed=5)
    z = (x - X.mean(0)) / X.std(0, unbiased=False)  # StandardScaler
    kernel = torch.exp(-gamma * torch.cdist(z, z) ** 2)
    phi = features(x)
    assert torch.allclose(phi @ phi.T, kernel, atol=0.03)


def test_components_split_over_gammas() -> None:
    features = RBFFeatures(n_components=10, gammas=(1.0, 2.0, 3.0, 4.0)).fit(_states())
    assert features.sizes == (3, 3, 2, 2)
    assert features(_states(7)).shape == (7, 10)
    samplers = [s for _, s in features.pipeline_.named_steps["features"].transformer_list]
    assert [s.n_components for s in samplers] == [3, 3, 2, 2]
    assert [s.gamma for s in samplers] == [1.0, 2.0, 3.0, 4.0]


def test_deterministic_given_seed() -> None:
    X, x = _states(), _states(9, seed=2)
    a = RBFFeatures(seed=7).fit(X)(x)
    b = RBFFeatures(seed=7).fit(X)(x)
    c = RBFFeatures(seed=8).fit(X)(x)
    assert torch.equal(a, b)
    assert not torch.allclose(a, c)


def test_frozen_after_fit() -> None:
    features = RBFFeatures().fit(_states())
    x = _states(5, seed=3)
    before = features(x)
    with pytest.raises(RuntimeError, match="already fitted"):
        features.fit(_states(seed=4))
    assert torch.equal(features(x), before)
    assert not any(t.requires_grad for t in (features._mean, features._scale, features._W, features._b))
    assert not features(x).requires_grad


def test_state_dict_round_trip(tmp_path) -> None:
    features = RBFFeatures(n_components=30, gammas=(2.0, 0.5), seed=1).fit(_states())
    path = tmp_path / "features.pt"
    torch.save(features.state_dict(), path)
    restored = RBFFeatures.from_state_dict(torch.load(path, weights_only=True))
    x = _states(11, seed=6)
    assert torch.equal(restored(x), features(x))
    assert restored.pipeline_ is None
    assert (restored.n_components, restored.gammas, restored.seed) == (30, (2.0, 0.5), 1)


def test_bad_state_dict() -> None:
    state = RBFFeatures(n_components=30, gammas=(2.0, 0.5)).fit(_states()).state_dict()
    with pytest.raises(ValueError, match="missing the keys"):
        RBFFeatures.from_state_dict({k: v for k, v in state.items() if k != "scale"})
    with pytest.raises(ValueError, match="do not match"):
        RBFFeatures.from_state_dict({**state, "n_components": 40})


def test_unfitted_use_raises() -> None:
    features = RBFFeatures()
    with pytest.raises(RuntimeError, match="not fitted"):
        features(_states(3))
    with pytest.raises(RuntimeError, match="not fitted"):
        features.state_dict()


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"n_components": 3}, "n_components"),
        ({"n_components": 400.0}, "n_components"),
        ({"gammas": ()}, "gammas"),
        ({"gammas": (1.0, -1.0)}, "gammas"),
        ({"gammas": (float("nan"),)}, "gammas"),
        ({"seed": -1}, "seed"),
    ],
)
def test_bad_constructor_arguments(kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        RBFFeatures(**kwargs)


def test_bad_states() -> None:
    with pytest.raises(ValueError, match="shape"):
        RBFFeatures().fit(torch.zeros(10, dtype=DT))
    with pytest.raises(ValueError, match="shape"):
        RBFFeatures().fit(torch.zeros(1, 2, dtype=DT))
    bad = _states()
    bad[3, 1] = float("nan")
    with pytest.raises(ValueError, match="finite"):
        RBFFeatures().fit(bad)
    features = RBFFeatures().fit(_states())
    with pytest.raises(ValueError, match=r"shape \(batch >= 1, n=2\)"):
        features(torch.zeros(2, dtype=DT))
    with pytest.raises(ValueError, match=r"n=2"):
        features(torch.zeros(4, 3, dtype=DT))
    with pytest.raises(ValueError, match="finite"):
        features(torch.tensor([[0.0, float("inf")]], dtype=DT))


def test_samplers_draw_independent_random_features() -> None:
    """Each sampler has its own random stream: W_k / √(2γ_k) ~ N(0, 1) and b_k ~ U(0, 2π) of two samplers are
    uncorrelated (one shared stream would make them equal)."""
    features = RBFFeatures(n_components=400, gammas=(2.0, 0.5), seed=3).fit(_states())
    state = features.state_dict()
    (W1, W2), (b1, b2) = state["weights"], state["offsets"]
    for a, b in ((W1 / 2.0, W2 / 1.0), (b1, b2)):  # √(2γ) = 2 and 1
        r = np.corrcoef(a.reshape(-1).numpy(), b.reshape(-1).numpy())[0, 1]
        assert abs(r) < 0.2  # independent: |r| ~ 1/√200..400 ≈ 0.06
