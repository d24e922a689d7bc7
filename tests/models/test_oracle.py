"""OracleModel: the true F of every bundled env with zero uncertainty."""

import numpy as np
import pytest
import torch

from safelearn.envs import SYSTEMS
from safelearn.models import OracleModel

DT = torch.float64


def states(env, b: int = 6) -> torch.Tensor:
    rng = np.random.default_rng(0)
    return torch.as_tensor(np.stack([env.sample_initial_state(rng) for _ in range(b)]), dtype=DT) + 0.05


@pytest.mark.parametrize("name", sorted(SYSTEMS))
def test_oracle_returns_true_dynamics_and_zero_uncertainty(name):
    env = SYSTEMS[name]()
    model = OracleModel(env)
    x = states(env)
    b, n, c = x.shape[0], env.n, 1 + env.m
    jet = model.jet(x)
    torch.testing.assert_close(jet.M, torch.cat([env.drift(x)[:, :, None], env.gain(x)], dim=-1))
    torch.testing.assert_close(model.posterior(x).M, jet.M)
    torch.testing.assert_close(jet.A, torch.eye(n, dtype=DT))
    for value, shape in ((jet.B, (b, c, c)), (jet.g, (b, n)), (jet.beta12, (b, n, n)), (jet.G, (b, n, c))):
        assert tuple(value.shape) == shape
        assert (value == 0).all()
    assert (model.cross_covariance(x[:2], x) == 0).all()
    eps = 1e-6
    E = eps * torch.eye(n, dtype=DT)
    for i in range(b):
        fd = (env.drift(x[i] + E) - env.drift(x[i] - E)).T / (2 * eps)  # (n, n): column d = ∂f/∂x_d
        torch.testing.assert_close(jet.J[i], fd, rtol=1e-6, atol=1e-8)
    u = torch.as_tensor(np.linspace(env.action_low, env.action_high, b), dtype=DT)
    mean, cov = model.predict(x, u)
    torch.testing.assert_close(mean, env.xdot(x, u))
    assert (cov == 0).all()


def test_oracle_with_a_local_stand_in_and_bad_input():
    class Linear:  # ẋ = Fx x + g u, the smallest object with the env dynamics interface
        n, m = 3, 2
        Fx = torch.arange(9, dtype=DT).reshape(3, 3) / 10

        def drift(self, x):
            return x @ self.Fx.T

        def gain(self, x):
            return torch.ones(x.shape[0], 3, 2, dtype=DT)

    model = OracleModel(Linear())
    x = torch.randn(4, 3, dtype=DT)
    assert model.fit(x, x[:, :2], x) is model
    torch.testing.assert_close(model.jet(x).J, Linear.Fx.expand(4, 3, 3))
    with pytest.raises(ValueError, match=r"x must have shape \(batch, 3\)"):
        model.jet(torch.zeros(4, 2, dtype=DT))
    with pytest.raises(ValueError, match="callable drift"):
        OracleModel(object())
