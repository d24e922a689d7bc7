"""Tests of safelearn.barriers: derivatives, ECBF gains, and the exact CBC against the true dynamics."""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
import pytest
import torch
from torch import Tensor

from safelearn.barriers import (
    AngularSectorBarrier,
    Barrier,
    BarrierSet,
    HalfSpaceBarrier,
    check_k_alpha,
)
from safelearn.envs import PendulumEnv

BARRIERS: dict[str, Callable[[], Barrier]] = {
    "halfspace_mc": lambda: HalfSpaceBarrier(normal=(1.0, 0.0), offset=-0.8, k_alpha=(1.0, 2.0)),
    "halfspace_3d": lambda: HalfSpaceBarrier(
        normal=(0.3, -1.2, 2.0), offset=0.5, k_alpha=(2.0,), relative_degree=1
    ),
    "sector_pendulum": lambda: AngularSectorBarrier(
        index=0, center=math.pi / 4, half_width=math.pi / 8, k_alpha=(4, 4)
    ),
    "sector_3d": lambda: AngularSectorBarrier(
        index=2, center=1.0, half_width=0.5, k_alpha=(1.0,), relative_degree=1
    ),
}
DIMS = {"halfspace_mc": 2, "halfspace_3d": 3, "sector_pendulum": 2, "sector_3d": 3}


def random_states(n: int, batch: int = 12, seed: int = 0, scale: float = 3.0) -> Tensor:
    gen = torch.Generator().manual_seed(seed)
    return (torch.rand(batch, n, generator=gen, dtype=torch.float64) * 2 - 1) * scale


@pytest.mark.parametrize("key", sorted(BARRIERS))
def test_grad_and_hess_match_autograd(key: str) -> None:
    barrier = BARRIERS[key]()
    x = random_states(DIMS[key])
    h, a, hess = barrier.h(x), barrier.grad(x), barrier.hess(x)
    assert h.shape == (12,) and a.shape == x.shape and hess.shape == (12, x.shape[1], x.shape[1])
    assert h.dtype == a.dtype == hess.dtype == torch.float64
    for i in range(x.shape[0]):
        xi = x[i].clone().requires_grad_(True)
        (ag,) = torch.autograd.grad(barrier.h(xi.unsqueeze(0))[0], xi)
        ah = torch.autograd.functional.hessian(lambda z: barrier.h(z.unsqueeze(0))[0], x[i])
        torch.testing.assert_close(a[i], ag, rtol=1e-12, atol=1e-14)
        torch.testing.assert_close(hess[i], ah, rtol=1e-12, atol=1e-14)


@pytest.mark.parametrize("key", sorted(BARRIERS))
def test_is_safe_is_h_nonnegative(key: str) -> None:
    barrier = BARRIERS[key]()
    x = random_states(DIMS[key], batch=200, seed=1)
    safe = barrier.is_safe(x)
    assert safe.dtype == torch.bool
    assert torch.equal(safe, barrier.h(x) >= 0)
    assert safe.any() and (~safe).any()


def test_barrier_values() -> None:
    mc = BARRIERS["halfspace_mc"]()
    torch.testing.assert_close(
        mc.h(torch.tensor([[-0.5, 3.0]], dtype=torch.float64)), torch.tensor([0.3]).double()
    )
    pend = BARRIERS["sector_pendulum"]()
    theta = torch.tensor([math.pi / 4, math.pi / 8, 3 * math.pi / 8, math.pi], dtype=torch.float64)
    h = pend.h(torch.stack((theta, torch.zeros_like(theta)), dim=-1))
    expected = torch.tensor(
        [math.cos(math.pi / 8) - 1.0, 0.0, 0.0, math.cos(math.pi / 8) + math.cos(math.pi / 4)],
        dtype=torch.float64,
    )
    torch.testing.assert_close(h, expected, rtol=0, atol=1e-15)


def test_barrier_attributes() -> None:
    barrier = BARRIERS["sector_pendulum"]()
    assert barrier.relative_degree == 2
    assert barrier.k_alpha.dtype == torch.float64 and barrier.k_alpha.tolist() == [4.0, 4.0]


@pytest.mark.parametrize(
    ("factory", "match"),
    [
        (lambda: HalfSpaceBarrier((1.0, 0.0), -0.8, (-1.0, 2.0)), "Hurwitz"),
        (lambda: HalfSpaceBarrier((1.0, 0.0), -0.8, (1.0,)), "length"),
        (lambda: HalfSpaceBarrier((0.0, 0.0), -0.8, (1.0, 2.0)), "normal"),
        (lambda: HalfSpaceBarrier((1.0, math.nan), -0.8, (1.0, 2.0)), "normal"),
        (lambda: HalfSpaceBarrier((1.0, 0.0), math.inf, (1.0, 2.0)), "offset"),
        (lambda: HalfSpaceBarrier((1.0, 0.0), 0.0, (1.0,), relative_degree=0), "relative_degree"),
        (lambda: AngularSectorBarrier(-1, 0.0, 0.5, (1.0, 2.0)), "index"),
        (lambda: AngularSectorBarrier(0, 0.0, 0.0, (1.0, 2.0)), "half_width"),
        (lambda: AngularSectorBarrier(0, 0.0, math.pi, (1.0, 2.0)), "half_width"),
        (lambda: AngularSectorBarrier(0, math.nan, 0.5, (1.0, 2.0)), "center"),
    ],
)
def test_bad_barrier_args(factory: Callable[[], Barrier], match: str) -> None:
    with pytest.raises(ValueError, match=match):
        factory()


def test_barrier_rejects_wrong_state_shape() -> None:
    with pytest.raises(ValueError, match="x must"):
        BARRIERS["halfspace_mc"]().h(torch.zeros(4, 3, dtype=torch.float64))
    with pytest.raises(ValueError, match="x must"):
        BARRIERS["sector_3d"]().grad(torch.zeros(4, 2, dtype=torch.float64))


# ---- k_alpha ------------------------------------------------------------------------------------------


@pytest.mark.parametrize("k_alpha", [(1.0, 2.0), (4.0, 4.0), (0.5,), (6.0, 11.0, 6.0), (1.0, 3.0, 3.0)])
def test_check_k_alpha_accepts_hurwitz(k_alpha: tuple[float, ...]) -> None:
    check_k_alpha(k_alpha)
    check_k_alpha(torch.tensor(k_alpha), relative_degree=len(k_alpha))


@pytest.mark.parametrize(
    ("k_alpha", "relative_degree", "match"),
    [
        ((-1.0, 2.0), 2, "Hurwitz"),
        ((1.0, -2.0), 2, "Hurwitz"),
        ((1.0, 0.0), 2, "Hurwitz"),  # roots ±i: marginal, rejected
        ((0.0,), 1, "Hurwitz"),
        ((1.0, 1.0, 1.0), 3, "Hurwitz"),  # (s + 1)(s² + 1)
        ((1.0, 2.0, 3.0), 2, "length"),
        ((1.0, math.nan), 2, "finite"),
        ((1.0, math.inf), None, "finite"),
        ((), None, "non-empty"),
        (((1.0, 2.0),), None, "1-D"),
    ],
)
def test_check_k_alpha_rejects(k_alpha: tuple, relative_degree: int | None, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        check_k_alpha(k_alpha, relative_degree)


@pytest.mark.parametrize(
    ("r", "polynomial"), [(1, "s + k_1"), (2, "s^2 + k_2 s + k_1"), (3, "s^3 + k_3 s^2 + k_2 s + k_1")]
)
def test_a_refusal_writes_out_its_polynomial_and_suggests_gains_that_pass(r, polynomial) -> None:
    """The message names the argument, writes s^r + k_r s^(r-1) + ... + k_1 for this r and suggests the gains of
    (s + 1)^r, which pass the check and whose roots are all −1."""
    with pytest.raises(ValueError, match=r"^speed_k_alpha=") as refused:
        check_k_alpha((-1.0,) * r, r, name="speed_k_alpha")
    message = str(refused.value)
    assert f": {polynomial} has roots" in message
    suggested = [float(v) for v in message.split("speed_k_alpha=[")[-1].split("]")[0].split(",")]
    check_k_alpha(suggested, r)
    np.testing.assert_allclose(np.roots([1.0, *suggested[::-1]]), -1.0, atol=1e-4)


def test_check_k_alpha_agrees_with_roots() -> None:
    rng = np.random.default_rng(0)
    n_accepted = 0
    for _ in range(400):
        r = int(rng.integers(1, 5))
        k = rng.uniform(-1.0, 6.0, size=r)
        max_real = np.roots(np.concatenate(([1.0], k[::-1]))).real.max()
        if abs(max_real) < 1e-6:
            continue
        try:
            check_k_alpha(k, r)
            accepted = True
        except ValueError:
            accepted = False
        assert accepted == (max_real < 0), (k, max_real)
        n_accepted += accepted
    assert 50 < n_accepted < 350


def test_with_gains_changes_only_the_gains_and_validates_them():
    env = PendulumEnv()
    slow = env.barriers[0].with_gains((0.04, 0.4))
    assert slow.k_alpha.tolist() == [0.04, 0.4] and env.barriers[0].k_alpha.tolist() == [4.0, 4.0]
    x = torch.tensor([[2.0, 0.5], [3.0, -1.0]], dtype=torch.float64)
    assert torch.equal(slow.h(x), env.barriers[0].h(x)) and type(slow) is type(env.barriers[0])
    with pytest.raises(ValueError, match="not Hurwitz"):
        env.barriers[0].with_gains((1.0, -2.0))
    with pytest.raises(ValueError, match="length"):
        env.barriers[0].with_gains((1.0,))


# ---- BarrierSet: the safe set of several barriers -----------------------------------------------------------


def _cartpole_like() -> BarrierSet:
    """Both ends of a track on x1 and a sector on x3 of a 4-state system, mixed relative degrees."""
    return BarrierSet(
        {
            "left": HalfSpaceBarrier((1.0, 0.0, 0.0, 0.0), -2.4, k_alpha=(1.0, 2.0)),
            "right": HalfSpaceBarrier((-1.0, 0.0, 0.0, 0.0), -2.4, k_alpha=(1.0, 2.0)),
            "sector": AngularSectorBarrier(
                index=2, center=1.0, half_width=0.5, k_alpha=(3.0,), relative_degree=1
            ),
        }
    )


def test_a_state_is_safe_iff_every_barrier_is_nonnegative():
    barriers, x = _cartpole_like(), random_states(4, batch=200, seed=3)
    each = torch.stack([b.h(x) for b in barriers], dim=-1)
    assert torch.equal(barriers.h(x), each)
    assert torch.equal(barriers.min_h(x), each.min(-1).values)
    by_hand = (
        (x[:, 0] >= -2.4) & (x[:, 0] <= 2.4) & ((x[:, 2] - 1.0).abs() >= 0.5)
    )  # unsafe sector |x3 − 1| < 0.5
    assert torch.equal(barriers.is_safe(x), by_hand)
    assert 0 < int(by_hand.sum()) < 200


def test_a_set_is_indexed_by_position_and_name_and_a_single_barrier_is_a_set_of_one():
    barriers = _cartpole_like()
    assert barriers.names == ("left", "right", "sector") and len(barriers) == 3
    assert barriers["right"] is barriers[1] and list(barriers)[2] is barriers["sector"]
    one = BarrierSet(barriers["left"], name="track")
    assert one.names == ("track",) and one[0] is barriers["left"]
    named = BarrierSet([barriers[0], barriers[1]])
    assert named.names == ("h0", "h1") and BarrierSet(named).barriers == named.barriers


def test_with_gains_sets_one_vector_per_barrier_or_by_name_and_keeps_the_functions():
    barriers, x = _cartpole_like(), random_states(4, seed=5)
    by_name = barriers.with_gains({"left": (25.0, 10.0)})
    assert by_name["left"].k_alpha.tolist() == [25.0, 10.0] and by_name["right"] is barriers["right"]
    each = barriers.with_gains([(4.0, 4.0), (9.0, 6.0), (0.5,)])
    assert [b.k_alpha.tolist() for b in each] == [[4.0, 4.0], [9.0, 6.0], [0.5]]
    assert torch.equal(each.h(x), barriers.h(x))
    two = BarrierSet([barriers["left"], barriers["right"]]).with_gains((16.0, 8.0))  # one vector for both
    assert [b.k_alpha.tolist() for b in two] == [[16.0, 8.0], [16.0, 8.0]]
    with pytest.raises(ValueError, match="no barriers named"):
        barriers.with_gains({"middle": (1.0, 2.0)})
    with pytest.raises(
        ValueError, match=r"these have \{'left': 2, 'right': 2, 'sector': 1\}: give a mapping"
    ):
        barriers.with_gains((1.0, 2.0))  # the sector has relative degree 1


@pytest.mark.parametrize(
    ("barriers", "match"),
    [
        ([], "at least one"),
        ([HalfSpaceBarrier((1.0,), 0.0, k_alpha=(1.0,), relative_degree=1), "h"], "must be a Barrier"),
        ({"a b": HalfSpaceBarrier((1.0,), 0.0, k_alpha=(1.0,), relative_degree=1)}, "identifier"),
        ("left", "must be a Barrier, a sequence"),
    ],
)
def test_bad_sets_are_refused_with_one_line(barriers, match):
    with pytest.raises(ValueError, match=match):
        BarrierSet(barriers)
    with pytest.raises(ValueError, match="distinct"):
        h = HalfSpaceBarrier((1.0,), 0.0, k_alpha=(1.0,), relative_degree=1)
        BarrierSet([h, h], names=["a", "a"])


def test_a_state_on_the_boundary_h_equals_zero_is_safe_and_one_just_outside_is_not():
    """C = {h >= 0} (2.16) is closed: the boundary belongs to the safe set, for one barrier and for a set."""
    mc = BARRIERS["halfspace_mc"]()  # h = x_1 + 0.8
    edge = torch.tensor([[-0.8, 0.03], [-0.8 - 1e-9, 0.03]], dtype=torch.float64)
    assert mc.h(edge)[0] == 0.0 and mc.is_safe(edge).tolist() == [True, False]
    barriers = _cartpole_like()
    on_each = torch.tensor(  # left (x1 = -2.4), right (x1 = 2.4), sector (|x3 - 1| = 0.5): h_j = 0 exactly
        [[-2.4, 0.0, 0.0, 0.0], [2.4, 0.0, 0.0, 0.0], [0.0, 0.0, 1.5, 0.0]], dtype=torch.float64
    )
    assert torch.equal(barriers.h(on_each).diagonal(), torch.zeros(3, dtype=torch.float64))
    assert barriers.is_safe(on_each).all()
    outside = on_each + torch.tensor(
        [[-1e-9, 0, 0, 0], [1e-9, 0, 0, 0], [0, 0, -1e-9, 0]], dtype=torch.float64
    )
    assert not barriers.is_safe(outside).any()


def test_min_h_of_each_single_state_is_its_smallest_barrier_value():
    """min_h of a batch of one is the smallest h_j, whichever barrier it is (checked barrier by barrier)."""
    barriers, x = _cartpole_like(), random_states(4, batch=40, seed=7)
    by_barrier = [[float(b.h(x[i : i + 1])[0]) for b in barriers] for i in range(40)]
    smallest = [int(np.argmin(values)) for values in by_barrier]
    assert set(smallest) == {0, 1, 2}  # each barrier is the smallest at some state
    for i in range(40):
        assert float(barriers.min_h(x[i : i + 1])[0]) == min(by_barrier[i])
