"""Unit tests of ActorCritic.update: δ (2.46) by hand, the directions of the steps (2.47)/(2.49), the
surrogate (3.13), fail-safe handling of non-finite c, validation, and the state dict."""

import copy

import numpy as np
import pytest
import torch
from scipy.stats import norm

from safelearn.agents import ActorCritic, GaussianActor, LinearCritic, RBFFeatures
from safelearn.chance import constraint_fn
from safelearn.envs import MountainCarEnv
from safelearn.models.oracle import OracleModel
from safelearn.safety import cbc_form, chance_constraint

DT = torch.float64


@pytest.fixture(scope="module")
def features() -> RBFFeatures:
    return RBFFeatures().fit(torch.rand(1000, 2, generator=torch.Generator().manual_seed(0), dtype=DT))


def _agent(features: RBFFeatures, **kwargs) -> ActorCritic:
    return ActorCritic(GaussianActor(features, m=1, seed=1), LinearCritic(features, seed=2), **kwargs)


def _batch(b: int, seed: int = 3) -> dict[str, torch.Tensor]:
    gen = torch.Generator().manual_seed(seed)
    return {
        "x": torch.rand(b, 2, generator=gen, dtype=DT),
        "u": torch.randn(b, 1, generator=gen, dtype=DT),
        "reward": torch.randn(b, generator=gen, dtype=DT),
        "x_next": torch.rand(b, 2, generator=gen, dtype=DT),
        "terminal": torch.arange(b) % 2 == 0,
        "c": torch.randn(b, generator=gen, dtype=DT),
    }


@pytest.mark.parametrize("penalty", ["literal", "hinge"])
def test_td_error_by_hand(features: RBFFeatures, penalty: str) -> None:
    """δ = r − λ·penalty(c) + γ(1 − terminal)·v(x') − v(x), with v(x) = wᵀφ(x) + b computed here."""
    agent = _agent(features, gamma=0.9, penalty=penalty)
    batch = _batch(4)
    batch["c"] = torch.tensor([0.5, -0.3, -0.2, 0.7], dtype=DT)
    w, bias = (
        agent.critic.value_head.weight.detach()[0].clone(),
        agent.critic.value_head.bias.detach().clone(),
    )
    v = lambda x: features(x) @ w + bias  # noqa: E731
    lam = 2.0
    pen = batch["c"] if penalty == "literal" else batch["c"].clamp(min=0)
    not_terminal = torch.tensor([0.0, 1.0, 0.0, 1.0], dtype=DT)
    expected = batch["reward"] - lam * pen + 0.9 * not_terminal * v(batch["x_next"]) - v(batch["x"])
    info = agent.update(**batch, lam=lam)
    assert torch.allclose(info.td_error, expected, rtol=0, atol=1e-12)
    assert torch.allclose(info.penalty, lam * pen, rtol=0, atol=0)
    assert torch.allclose(info.reward, batch["reward"] - lam * pen, rtol=0, atol=0)
    assert info.critic_loss == pytest.approx(0.5 * float((expected**2).mean()), rel=1e-12)
    assert info.n_failed == 0


def test_one_transition_by_hand(features: RBFFeatures) -> None:
    """A single step with explicit numbers: r = 1, λ = 0.5, c = 0.4, γ = 0.5, v(x) = 2, v(x') = 4."""
    agent = _agent(features, gamma=0.5)
    with torch.no_grad():
        agent.critic.value_head.weight.zero_()
        agent.critic.value_head.bias.fill_(2.0)
    x = torch.tensor([[0.1, 0.2]], dtype=DT)
    args = dict(x=x, u=torch.zeros(1, 1, dtype=DT), reward=torch.ones(1, dtype=DT), x_next=x)
    info = agent.update(**args, terminal=torch.tensor([False]), c=torch.tensor([0.4], dtype=DT), lam=0.5)
    assert info.td_error.item() == pytest.approx(1 - 0.2 + 0.5 * 2 - 2)  # v(x') = v(x) = 2 here
    agent = _agent(features, gamma=0.5)
    with torch.no_grad():
        agent.critic.value_head.weight.zero_()
        agent.critic.value_head.bias.fill_(2.0)
    info = agent.update(**args, terminal=torch.tensor([True]), c=torch.tensor([0.4], dtype=DT), lam=0.5)
    assert info.td_error.item() == pytest.approx(1 - 0.2 - 2)  # terminal: no bootstrap


def test_integer_terminal_flags_end_the_bootstrap_like_bools(features: RBFFeatures) -> None:
    """terminal given as 0/1 integers: δ = r − λc + γ(1 − terminal)·v(x') − v(x), v computed here."""
    agent = _agent(features, gamma=0.9)
    batch = _batch(4)
    head = agent.critic.value_head
    w, bias = head.weight.detach()[0].clone(), head.bias.detach().clone()
    v = lambda x: features(x) @ w + bias  # noqa: E731
    terminal = torch.tensor([1, 0, 0, 1])
    not_terminal = torch.tensor([0.0, 1.0, 1.0, 0.0], dtype=DT)
    expected = batch["reward"] - 0.5 * batch["c"] + 0.9 * not_terminal * v(batch["x_next"]) - v(batch["x"])
    info = agent.update(**{**batch, "terminal": terminal}, lam=0.5)
    assert torch.allclose(info.td_error, expected, rtol=0, atol=1e-12)


@pytest.mark.parametrize("reparameterize", [False, True])
def test_update_reports_the_log_probability_and_the_actor_loss_of_its_batch(
    features: RBFFeatures, reparameterize: bool
) -> None:
    """log π(u|x) = Σ_m log N(u; μ(x), σ(x)²) (scipy) before the step, and the actor loss −mean δ·log π(u|x);
    with the pathwise penalty −mean (δ + λc)·log π(u|x) + λ·mean c(u), c(u) = 3u − 0.2 here."""
    agent = _agent(features, gamma=0.9, reparameterize=reparameterize)
    batch = _batch(5)
    mean, std = (t.detach().numpy() for t in agent.actor(batch["x"]))
    log_prob = norm.logpdf(batch["u"].numpy(), mean, std).sum(-1)
    lam = 2.0
    info = agent.update(**batch, lam=lam, constraint=lambda u: 3.0 * u[:, 0] - 0.2)
    np.testing.assert_allclose(info.log_prob.numpy(), log_prob, rtol=1e-12, atol=0)
    delta, c = info.td_error.numpy(), batch["c"].numpy()  # δ itself is checked by test_td_error_by_hand
    if reparameterize:
        c_u = 3.0 * batch["u"][:, 0].numpy() - 0.2
        expected = -np.mean((delta + lam * c) * log_prob) + lam * np.mean(c_u)
    else:
        expected = -np.mean(delta * log_prob)
    assert info.actor_loss == pytest.approx(expected, rel=1e-12)


def test_defaults_are_the_thesis_hyperparameters(features: RBFFeatures) -> None:
    """Section 4.3: Adam with learning rates 4e-5 (actor) and 1e-5 (critic); γ = 0.99, the literal penalty
    (3.13) and failed_c = 100 are the documented defaults the thesis leaves open."""
    agent = ActorCritic(GaussianActor(features), LinearCritic(features))
    assert [g["lr"] for g in agent.actor_optimizer.param_groups] == [4e-5]
    assert [g["lr"] for g in agent.critic_optimizer.param_groups] == [1e-5]
    assert (agent.gamma, agent.penalty, agent.failed_c) == (0.99, "literal", 100.0)
    assert not agent.reparameterize


def test_step_directions(features: RBFFeatures) -> None:
    """Adam's first step moves each weight by −lr·sign(∂loss); check the signs of (2.47) and (2.49).

    Critic: ∂(½δ²)/∂w = −δ·φ(x), so w moves along sign(mean δφ). Actor mean head: ∂(−δ log π)/∂W_μ =
    −δ·(u − μ)/σ²·φ, so W_μ moves along sign(mean δ(u − μ)/σ²·φ).
    """
    agent = _agent(features, actor_lr=1e-3, critic_lr=1e-2)
    batch = _batch(8)
    w0 = agent.critic.value_head.weight.detach().clone()
    W0 = agent.actor.mean_head.weight.detach().clone()
    mean, std = (t.detach() for t in agent.actor(batch["x"]))
    info = agent.update(**batch, lam=0.3)
    phi = features(batch["x"])
    delta = info.td_error
    critic_grad = (delta[:, None] * phi).mean(0)  # −∂(½δ²)/∂w
    actor_grad = (delta[:, None] * (batch["u"] - mean) / std**2 * phi).mean(0)  # −∂(−δ log π)/∂W_μ
    for step, grad, lr in [
        (agent.critic.value_head.weight.detach()[0] - w0[0], critic_grad, 1e-2),
        (agent.actor.mean_head.weight.detach()[0] - W0[0], actor_grad, 1e-3),
    ]:
        big = grad.abs() > 1e-4  # Adam's eps = 1e-8 shortens the first step by a factor 1/(1 + eps/|g|)
        assert big.sum() > 300
        assert torch.allclose(step[big], lr * torch.sign(grad[big]), rtol=1e-3, atol=0)
        assert (step.abs() <= lr * (1 + 1e-9)).all()


def test_non_finite_c_is_a_counted_violation(features: RBFFeatures) -> None:
    agent = _agent(features, failed_c=7.0)
    batch = _batch(4)
    batch["c"] = torch.tensor([float("nan"), float("inf"), -float("inf"), 0.3], dtype=DT)
    info = agent.update(**batch, lam=2.0)
    assert info.n_failed == 3
    assert torch.equal(info.penalty, torch.tensor([14.0, 14.0, 14.0, 0.6], dtype=DT))
    assert all(torch.isfinite(t).all() for t in (info.td_error, info.reward, info.log_prob))
    assert np.isfinite(info.critic_loss) and np.isfinite(info.actor_loss)
    params = [*agent.actor.parameters(), *agent.critic.parameters()]
    assert all(torch.isfinite(p).all() for p in params)
    hinge = _agent(features, penalty="hinge", failed_c=7.0).update(**batch, lam=2.0)
    assert torch.equal(hinge.penalty, torch.tensor([14.0, 14.0, 14.0, 0.6], dtype=DT))


def test_failed_pathwise_constraint_stays_finite(features: RBFFeatures) -> None:
    agent = _agent(features, reparameterize=True)
    batch = _batch(3)
    info = agent.update(
        **batch, lam=1.0, constraint=lambda u: torch.full((3,), float("inf"), dtype=DT) + u[:, 0]
    )
    assert np.isfinite(info.actor_loss)
    assert all(torch.isfinite(p).all() for p in agent.actor.parameters())


def test_reparameterised_action_is_the_sampled_one(features: RBFFeatures) -> None:
    """The pathwise term sees μ + σε = u exactly and its gradient is λ·∂c/∂u·∂u/∂θ."""
    agent = _agent(features, reparameterize=True, actor_lr=1e-3)
    batch = _batch(5)
    seen = []

    def constraint(u: torch.Tensor) -> torch.Tensor:
        seen.append(u)
        return 3.0 * u[:, 0]

    agent.update(**batch, lam=1.0, constraint=constraint)
    assert torch.allclose(seen[0].detach(), batch["u"], rtol=0, atol=1e-14) and seen[0].requires_grad


def test_mountain_car_steps_with_the_oracle_constraint(features: RBFFeatures) -> None:
    """Integration: Algorithm 1 on the true Mountain Car for a few steps, c from (3.7) under the oracle."""
    env = MountainCarEnv()
    space = env.observation_space
    states = torch.as_tensor(np.random.default_rng(0).uniform(space.low, space.high, size=(1000, 2)))
    feats = RBFFeatures().fit(states)
    agent = ActorCritic(GaussianActor(feats), LinearCritic(feats), reparameterize=True)
    model, gen = OracleModel(env), torch.Generator().manual_seed(0)
    x = torch.tensor([[-0.5, 0.0]], dtype=DT)
    for _ in range(5):
        u = agent.actor.sample(x, gen)  # Algorithm 1, line 4
        step = env.transition(x, u)  # line 5 (the env clips u)
        form = cbc_form(model, env.barriers[0], x)
        c = chance_constraint(form, step.action, p=0.95, zeta=0.1)
        info = agent.update(
            x,
            u,
            env.reward(x, step.action, step.state),
            step.state,
            env.terminal(step.state),
            c,
            lam=0.05,
            constraint=constraint_fn(form, p=0.95, zeta=0.1),
        )
        assert np.isfinite(info.actor_loss) and info.n_failed == 0
        x = step.state


def test_state_dict_includes_the_optimisers(features: RBFFeatures) -> None:
    agent = _agent(features, actor_lr=1e-2, critic_lr=1e-2)
    for seed in range(3):
        agent.update(**_batch(4, seed), lam=0.5)
    restored = _agent(features, actor_lr=1e-2, critic_lr=1e-2)
    restored.load_state_dict(copy.deepcopy(agent.state_dict()))
    weights_only = _agent(features, actor_lr=1e-2, critic_lr=1e-2)  # weights without the Adam moments
    weights_only.actor.load_state_dict(agent.actor.state_dict())
    weights_only.critic.load_state_dict(agent.critic.state_dict())
    for a in (agent, restored, weights_only):
        a.update(**_batch(4, 9), lam=0.5)
    same = lambda a, b: all(torch.equal(p, q) for p, q in zip(a.parameters(), b.parameters(), strict=True))  # noqa: E731
    assert same(agent.actor, restored.actor) and same(agent.critic, restored.critic)
    assert not same(agent.actor, weights_only.actor)
    with pytest.raises(ValueError, match="missing"):
        restored.load_state_dict({"actor": agent.actor.state_dict()})


@pytest.mark.parametrize("lam", [-0.1, float("nan"), float("inf"), True, "auto"])
def test_bad_lambda(features: RBFFeatures, lam) -> None:
    with pytest.raises(ValueError, match="lam must be"):
        _agent(features).update(**_batch(2), lam=lam)


def test_bad_batches(features: RBFFeatures) -> None:
    agent = _agent(features)
    for key, value, match in [
        ("x", torch.zeros(2, 3, dtype=DT), "x must have shape"),
        ("u", torch.zeros(2, dtype=DT), "u must have shape"),
        ("reward", torch.zeros(3, dtype=DT), "reward must have shape"),
        ("c", torch.zeros(2, 1, dtype=DT), "c must have shape"),
        ("terminal", torch.tensor([0.5, 0.0]), "terminal must be bool"),
        ("reward", torch.tensor([0.0, float("nan")], dtype=DT), "reward must be finite"),
        ("x_next", torch.tensor([[0.0, 0.0], [float("inf"), 0.0]], dtype=DT), "x_next must be finite"),
    ]:
        with pytest.raises(ValueError, match=match):
            agent.update(**{**_batch(2), key: value}, lam=0.0)
    with pytest.raises(ValueError, match=r"x must have shape \(b >= 1, n\)"):  # an empty batch: no step
        agent.update(**_batch(0), lam=0.0)
    with pytest.raises(ValueError, match="constraint must be given"):
        _agent(features, reparameterize=True).update(**_batch(2), lam=1.0)
    info = agent.update(**{**_batch(2), "terminal": torch.tensor([1, 0])}, lam=0.0)  # 0/1 is accepted
    assert info.td_error.shape == (2,)


@pytest.mark.parametrize(
    "kwargs, match",
    [
        ({"actor_lr": 0.0}, "actor_lr"),
        ({"critic_lr": float("nan")}, "critic_lr"),
        ({"gamma": 1.5}, "gamma"),
        ({"penalty": "square"}, "penalty"),
        ({"failed_c": float("inf")}, "failed_c"),
        ({"failed_c": -1.0}, "failed_c"),
    ],
)
def test_bad_constructor_arguments(features: RBFFeatures, kwargs: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        _agent(features, **kwargs)


@pytest.mark.parametrize(
    "std_bias, own_features",
    [(21.0, False), (5.0, False), (0.0, True)],
    ids=["softplus-linear-part", "softplus-curved-part", "actor-on-its-own-features"],
)
def test_closed_form_gradients_match_autograd(
    features: RBFFeatures, std_bias: float, own_features: bool
) -> None:
    """The update's closed-form gradients of ½·mean δ² (2.47) and −mean δ·log π(u|x) (2.49) are autograd's:
    ten updates equal ten autograd steps of the same Adam to rounding. A σ head at 21 runs softplus above torch's
    threshold 20 (softplus(s) = s) on some rows, one at 5 where softplus(s) = s + 0.0067 still; an actor on a
    feature map of its own (not the critic's) is stepped on its own features."""
    agent = _agent(features, actor_lr=1e-2, critic_lr=1e-2)
    if own_features:
        states = torch.rand(1000, 2, generator=torch.Generator().manual_seed(5), dtype=DT)
        actor = GaussianActor(RBFFeatures(seed=5).fit(states), m=1, seed=1)
        agent = ActorCritic(actor, agent.critic, actor_lr=1e-2, critic_lr=1e-2)
    with torch.no_grad():
        agent.actor.std_head.bias.fill_(std_bias)
    ref = copy.deepcopy(agent)
    actor, critic = ref.actor, ref.critic
    a_opt = torch.optim.Adam(actor.parameters(), lr=1e-2)
    c_opt = torch.optim.Adam(critic.parameters(), lr=1e-2)
    for step in range(10):
        batch = _batch(5, seed=step)
        agent.update(**batch, lam=0.5)
        with torch.no_grad():
            v_next = critic(batch["x_next"])
        surrogate = batch["reward"] - 0.5 * batch["c"]
        td = surrogate + 0.99 * (~batch["terminal"]).to(DT) * v_next - critic(batch["x"])
        c_opt.zero_grad()
        (0.5 * td.pow(2).mean()).backward()
        c_opt.step()
        log_prob = actor.distribution(batch["x"]).log_prob(batch["u"]).sum(-1)
        a_opt.zero_grad()
        (-(td.detach() * log_prob).mean()).backward()
        a_opt.step()
    mine_all = [*agent.actor.parameters(), *agent.critic.parameters()]
    for mine, theirs in zip(mine_all, [*actor.parameters(), *critic.parameters()], strict=True):
        torch.testing.assert_close(mine, theirs, rtol=1e-12, atol=1e-12)
