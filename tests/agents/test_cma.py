"""CMA-ES policy search: the lexicographic ranking (against the rule stated pairwise, over random mixes of
objectives and violations), which policy a search ends with and what CMA-ES is told, the two constraint forms
against hand computation, the search space (the actor's mean head), warm starts, the schedule, restarts, and a
search that solves Mountain Car."""

from __future__ import annotations

import functools
import itertools
import math

import cma
import numpy as np
import pytest
import torch

from safelearn.agents.affine import affine_policy
from safelearn.agents.optimizers.cma import CMAPolicySearch, Scores
from safelearn.agents.policy import rbf_policy
from safelearn.agents.sources import LearnedModel
from safelearn.chance import ChanceConstraint
from safelearn.envs import MountainCarEnv
from safelearn.envs.cartpole import THETA_LIMIT, CartPoleEnv
from safelearn.models.oracle import OracleModel
from safelearn.models.rollout import true_rollout
from safelearn.seeding import Streams
from tests.agents.known_cases import AT_THE_LIMIT, pump, threshold

DT = torch.float64
ENV = MountainCarEnv(integrator="semi_implicit")
POLICY = functools.partial(rbf_policy, low=[-1.2, -0.07], high=[0.6, 0.07])
CONSTRAINT = ChanceConstraint(0.95, 0.1)


def search(seed: int = 0, **kwargs) -> CMAPolicySearch:
    options = {"popsize": 6, "generations": 2, "starts": 3, "horizon": 40, "margin": 0.05} | kwargs
    return CMAPolicySearch(ENV, Streams(seed), POLICY, **options)


def source(seed: int = 0, horizon: int = 999) -> LearnedModel:
    return LearnedModel(ENV, OracleModel(ENV), horizon, Streams(seed).numpy("rollout_starts"))


def scores(objective, violation, feasible) -> Scores:
    n = len(objective)
    zeros = torch.zeros(n, dtype=DT)
    return Scores(
        torch.tensor(objective, dtype=DT),
        torch.tensor(violation, dtype=DT),
        torch.tensor(feasible),
        zeros,
        zeros,
        zeros,
        zeros,
    )


def test_candidates_rank_feasible_first_by_objective_then_infeasible_by_violation():
    s = scores([5.0, 9.0, 100.0, 7.0, 200.0], [0.0, 0.0, 0.3, 0.0, 0.1], [True, True, False, True, False])
    assert s.order() == [1, 3, 0, 4, 2]  # a large objective does not buy an infeasible candidate a place
    assert s.key(4) < s.key(2) and s.key(0) < s.key(4)
    assert s.pick(3).objective.tolist() == [7.0]


def test_theta_is_the_mean_head_and_round_trips():
    opt = search()
    theta = opt.theta()
    assert theta.shape == (401,)  # 400 RBF weights + the bias of the one action
    new = torch.linspace(-1, 1, 401, dtype=DT)
    opt.set_theta(new)
    torch.testing.assert_close(opt.theta(), new)
    x = torch.tensor([[-0.5, 0.0]], dtype=DT)
    phi = opt.policy.features(x)
    torch.testing.assert_close(opt.policy.mean_action(x), phi @ new[:400, None] + new[400])


def test_the_state_constraint_and_the_objective_match_a_hand_computation():
    opt = search(constraint="state", progress_index=0, progress_weight=10.0)
    x0 = torch.tensor([[-0.55, 0.0], [-0.78, -0.02]], dtype=DT)
    theta = opt.theta()[None]
    s = opt._scores(source(), CONSTRAINT, theta, x0)
    roll = true_rollout(ENV, opt.policy.mean_action, x0, 40)  # the oracle model is the true system
    h = ENV.barriers[0].h(roll.states[1:].reshape(-1, 2)).reshape(40, 2)
    violation = (0.05 - h).clamp_min(0)[roll.alive].sum()
    ret = (roll.rewards * roll.alive).sum(0)
    progress = 10.0 * (roll.states[..., 0].max(0).values - x0[:, 0])
    torch.testing.assert_close(s.violation, violation[None])
    torch.testing.assert_close(s.objective, (ret + progress).mean()[None])
    assert bool(s.feasible[0]) == bool((h[roll.alive] >= 0.05).all())
    assert not bool(s.feasible[0])  # the start at -0.78 is already inside the margin


def test_the_chance_constraint_counts_every_model_step():
    opt = search(constraint="chance")
    x0 = torch.tensor([[-0.5, 0.0], [-0.76, -0.03]], dtype=DT)
    s = opt._scores(source(), CONSTRAINT, opt.theta()[None], x0)
    roll = true_rollout(ENV, opt.policy.mean_action, x0, 40)
    c = CONSTRAINT.values(
        OracleModel(ENV), ENV.barriers[0], roll.states[:-1][roll.alive], roll.actions[roll.alive]
    )
    torch.testing.assert_close(s.violation, c.clamp_min(0).sum()[None])
    assert bool(s.feasible[0]) == bool((c < 0).all())
    assert int((c >= 0).sum()) > 0  # moving left near the boundary breaks (3.7)


def test_a_failed_rollout_is_infeasible_with_infinite_violation():
    class Broken(OracleModel):
        def mean(self, x):
            return torch.full((x.shape[0], 2, 2), math.nan, dtype=DT)

    opt = search(constraint="state")
    src = LearnedModel(ENV, Broken(ENV), 20, Streams(0).numpy("rollout_starts"))
    s = opt._scores(src, CONSTRAINT, opt.theta()[None], torch.tensor([[-0.5, 0.0]], dtype=DT))
    assert not bool(s.feasible[0]) and math.isinf(float(s.violation[0]))


def test_an_improvement_never_ranks_below_the_incumbent_and_warm_starts_follow_the_schedule():
    opt = search(generations=3, warm_generations=1, warm_every=2, constraint="state")
    src = source(horizon=40)
    first = opt.improve(src, CONSTRAINT)
    assert first["search/generations"] == 3 and len(opt.history) == 3
    es = opt._es
    theta = opt.theta()
    second = opt.improve(src, CONSTRAINT)  # iteration 2: off the schedule, the policy stays
    assert second == {"search/generations": 0.0} and len(opt.history) == 3 and torch.equal(opt.theta(), theta)
    third = opt.improve(src, CONSTRAINT)  # iteration 3 searches again, from the same CMA-ES state
    assert third["search/generations"] == 1 and len(opt.history) == 4 and opt._es is es
    assert [r["iteration"] for r in opt.history] == [1.0, 1.0, 1.0, 3.0]
    assert [r["step"] for r in opt.history] == [1.0, 2.0, 3.0, 4.0]
    # the incumbent is among the candidates: the result never ranks below it on the same starts
    opt2 = search(seed=1, generations=2, constraint="state")
    x0 = source(seed=1).starts(3)
    before = opt2._scores(source(seed=1, horizon=40), CONSTRAINT, opt2.theta()[None], x0)
    opt2.improve(source(seed=1, horizon=40), CONSTRAINT)  # draws the same starts from the same stream
    after = opt2._scores(source(seed=1, horizon=40), CONSTRAINT, opt2.theta()[None], x0)
    assert after.key(0) <= before.key(0)


@pytest.mark.parametrize(
    ("name", "value"),
    [
        ("popsize", 1),
        ("constraint", "soft"),
        ("sigma0", 0.0),
        ("trust", 0.0),
        ("trust", 1.5),
        ("trust", True),
    ],
)
def test_bad_settings_are_refused(name, value):
    with pytest.raises(ValueError, match=name):
        search(**{name: value})


def test_generations_improve_the_best_feasible_objective():
    """On the oracle with the state margin, the search's best feasible objective (return + progress) grows."""
    opt = CMAPolicySearch(
        ENV,
        Streams(0),
        POLICY,
        sigma0=1.0,
        generations=12,
        starts=4,
        horizon=150,
        constraint="state",
        margin=0.05,
        progress_index=0,
        progress_weight=100.0,
    )
    src = source(horizon=150)
    x0 = src.starts(4)
    start = opt._scores(src, CONSTRAINT, opt.theta()[None], x0)
    metrics = opt.improve(source(horizon=150), CONSTRAINT)  # the same stream: the same starts
    assert metrics["policy/feasible"] == 1.0
    assert metrics["policy/objective"] > float(start.objective[0]) + 10.0
    best = [r["search/best_feasible_objective"] for r in opt.history]
    assert max(best[6:]) > max(best[:3])


def flat_scores(opt: CMAPolicySearch, improving: bool = False):
    """Replace the rollouts by scores that are all alike (flat ranks) or whose best improves every call."""
    calls = []

    def fake(source, constraint, thetas, x0):
        calls.append(thetas)
        P = thetas.shape[0]
        level = float(len(calls)) if improving else 0.0
        return scores([level] * P, [0.0] * P, [True] * P)

    opt._scores = fake
    return calls


def test_a_search_stuck_for_patience_generations_restarts_from_the_incumbent():
    opt = search(generations=7, patience=2, constraint="state")
    flat_scores(opt)
    incumbent = opt.theta()
    first = opt._fresh(incumbent)  # what improve() builds first, drawn from the same stream
    opt._searches = 0
    metrics = opt.improve(source(), CONSTRAINT)
    assert metrics["search/restarts"] == 3  # after generations 2, 4 and 6 of 7 (never after the last)
    assert opt._searches == 4 and len(opt.history) == 7  # the first search and 3 restarts
    # nothing beat the incumbent: the policy stays, and the next warm start continues the first search
    assert torch.equal(opt.theta(), incumbent)
    assert opt._es.countiter == 2 and opt._es.sigma0 == first.sigma0
    # each restart draws from its own child stream, so the restarted searches propose other candidates
    restarted = opt._fresh(incumbent)
    assert not torch.equal(torch.as_tensor(restarted.ask()[0]), torch.as_tensor(first.ask()[0]))
    torch.testing.assert_close(torch.as_tensor(restarted.mean), incumbent)


def test_no_restart_without_patience_while_the_best_improves_or_after_the_last_generation():
    opt = search(generations=6, patience=None, constraint="state")
    flat_scores(opt)
    assert opt.improve(source(), CONSTRAINT)["search/restarts"] == 0 and opt._es.countiter == 6
    opt = search(generations=6, patience=1, constraint="state")
    flat_scores(opt, improving=True)
    assert opt.improve(source(), CONSTRAINT)["search/restarts"] == 0 and opt._es.countiter == 6
    opt = search(generations=4, patience=2, constraint="state")  # stuck after generations 2 and 4 (the last)
    flat_scores(opt)
    assert opt.improve(source(), CONSTRAINT)["search/restarts"] == 1 and opt._searches == 2


# ------------------------------------------------------------------------------------ the rank order, by rule
def better(s: Scores, i: int, j: int) -> bool:
    """The module's ranking stated pairwise: candidate i beats j if only i is feasible, if both are feasible and
    i has the larger objective J, or if both are infeasible and i has the smaller violation V."""
    fi, fj = bool(s.feasible[i]), bool(s.feasible[j])
    if fi != fj:
        return fi
    if fi:
        return float(s.objective[i]) > float(s.objective[j])
    return float(s.violation[i]) < float(s.violation[j])


def random_scores(rng: np.random.Generator, n: int, feasible_share: float | None = None) -> Scores:
    """n candidates of a random mix: objectives of either sign, some tied; the feasible ones (a random share, or
    ``feasible_share``) with V = 0 (as a search scores them), the infeasible ones with V = 0 (c = 0 exactly:
    broken, nothing in excess), a positive V (some tied) or V = inf (a failed rollout). The return, goal share,
    steps and unsafe states differ from J, V and feasibility, and from candidate to candidate."""
    feasible = rng.random(n) < (rng.random() if feasible_share is None else feasible_share)
    objective = np.where(rng.random(n) < 0.3, rng.integers(-2, 3, n), rng.normal(0.0, 50.0, n))
    kind = rng.integers(0, 4, n)
    violation = np.select([kind == 0, kind == 1], [0.0, math.inf], np.round(rng.exponential(1.0, n), 1))
    s = scores(objective.tolist(), np.where(feasible, 0.0, violation).tolist(), feasible.tolist())
    progress = (
        torch.arange(n, dtype=DT) * 7 % 10
    )  # J = return + progress: the best return is not the best J's
    i = torch.arange(n, dtype=DT)
    return s._replace(
        ret=s.objective - progress, goal=(3 * i + 1) % 4 / 4, steps=40 - i, unsafe=1 + 5 * i % 7
    )


def concat(parts: list[Scores]) -> Scores:
    return Scores(*(torch.cat(v) for v in zip(*parts, strict=True)))


def test_the_rank_order_follows_the_rule_for_random_mixes_of_objectives_and_violations():
    rng = np.random.default_rng(0)
    for _ in range(300):
        s = random_scores(rng, int(rng.integers(1, 10)))
        n, order = len(s.objective), s.order()
        assert sorted(order) == list(range(n))
        for a in range(n):
            for b in range(n):
                if better(s, a, b):
                    assert s.key(a) < s.key(b), (s, a, b)
        for first, second in itertools.pairwise(order):
            assert not better(s, second, first), (s, order)


def test_an_infeasible_candidate_never_outranks_a_feasible_one_whatever_the_signs_and_sizes():
    # the feasible ones: very negative objectives; the infeasible ones: huge objectives, V = 0 or tiny
    s = scores([-1e6, 1e6, -3.0, 1e9], [0.0, 0.0, 0.0, 1e-12], [True, False, True, False])
    assert s.order() == [2, 0, 1, 3]
    for feasible in (0, 2):
        for infeasible in (1, 3):
            assert s.key(feasible) < s.key(infeasible)


def test_feasible_candidates_rank_by_the_larger_objective_also_below_zero():
    s = scores([-5.0, -0.5, -50.0, 0.0, 3.0], [0.0] * 5, [True] * 5)
    assert s.order() == [4, 3, 1, 0, 2]


def test_infeasible_candidates_rank_by_the_smaller_violation_and_failed_rollouts_last():
    s = scores([9.0, -9.0, 0.0, 100.0, -1.0], [math.inf, 2.0, 0.5, math.inf, 0.0], [False] * 5)
    order = s.order()
    assert order[:3] == [4, 2, 1] and set(order[3:]) == {0, 3}  # the objective plays no part here


# ----------------------------------------------------------------------------- which policy a search keeps
class Recorded:
    """Stands in for the rollouts of ``opt``: random scores for every candidate batch, and every (θ, its scores,
    the CMA-ES instance that proposed it) recorded; the first batch is the incumbent."""

    def __init__(
        self, opt: CMAPolicySearch, rng: np.random.Generator, feasible_share: float | None = None
    ) -> None:
        self.opt, self.rng, self.feasible_share = opt, rng, feasible_share
        self.thetas: list[torch.Tensor] = []
        self.parts: list[Scores] = []
        self.searches: list[object] = []
        self.starts: list[torch.Tensor] = []
        opt._scores = self

    def __call__(self, source, constraint, thetas, x0) -> Scores:
        self.starts.append(x0)
        s = random_scores(self.rng, thetas.shape[0], self.feasible_share)
        for i in range(thetas.shape[0]):
            self.thetas.append(thetas[i].clone())
            self.parts.append(s.pick(i))
            self.searches.append(self.opt._es)
        return s

    def best(self) -> list[int]:
        """The rows that no other row beats."""
        s = concat(self.parts)
        n = len(self.parts)
        return [i for i in range(n) if not any(better(s, j, i) for j in range(n))]


@pytest.mark.parametrize("patience", [None, 2])
@pytest.mark.parametrize("feasible_share", [None, 0.0], ids=["mixed", "none-feasible"])
def test_a_search_ends_with_the_best_ranked_policy_among_the_incumbent_and_every_candidate(
    patience, feasible_share
):
    found = set()  # where the best was: the incumbent (-1) or a generation
    for seed in range(8):
        opt = search(seed=seed, generations=6, patience=patience)
        record = Recorded(opt, np.random.default_rng(seed), feasible_share)
        metrics = opt.improve(source(seed), CONSTRAINT)
        assert len(record.parts) == 1 + 6 * opt.popsize
        best = record.best()
        found |= {(i - 1) // opt.popsize for i in best}
        chosen = [i for i in best if torch.equal(opt.theta(), record.thetas[i])]
        assert chosen, (seed, best)
        winner = record.parts[chosen[0]]
        assert metrics["policy/feasible"] == float(winner.feasible[0])
        assert metrics["policy/objective"] == float(winner.objective[0])
        assert metrics["policy/violation"] == float(winner.violation[0])
        assert metrics["policy/return"] == float(winner.ret[0])
        assert metrics["policy/goal"] == float(winner.goal[0])
        assert metrics["policy/steps"] == float(winner.steps[0])
        assert metrics["policy/unsafe_visits"] == float(winner.unsafe[0])
        # the next warm start continues the search (the first or a restart) that proposed the policy
        assert opt._es is (record.searches[chosen[0]] if chosen[0] else record.searches[1])
    assert {-1, 5} < found  # the draws put the best at the incumbent, in the last and in earlier generations


def scripted(opt: CMAPolicySearch, incumbent: Scores, candidates) -> None:
    """Rollouts replaced: the incumbent scores ``incumbent``, a batch of P candidates ``candidates(P)``."""
    calls = []

    def fake(source, constraint, thetas, x0):
        calls.append(thetas)
        return incumbent if len(calls) == 1 else candidates(thetas.shape[0])

    opt._scores = fake


def test_a_feasible_incumbent_with_a_negative_objective_stays_against_infeasible_candidates():
    opt = search(generations=3)
    incumbent = opt.theta()
    scripted(opt, scores([-40.0], [0.0], [True]), lambda P: scores([1e3] * P, [0.0] * P, [False] * P))
    metrics = opt.improve(source(), CONSTRAINT)
    assert torch.equal(opt.theta(), incumbent) and metrics["policy/objective"] == -40.0


def test_an_infeasible_incumbent_gives_way_to_a_feasible_candidate_with_a_lower_objective():
    opt = search(generations=2)
    incumbent = opt.theta()
    scripted(opt, scores([50.0], [0.3], [False]), lambda P: scores([-7.0] * P, [0.0] * P, [True] * P))
    metrics = opt.improve(source(), CONSTRAINT)
    assert not torch.equal(opt.theta(), incumbent)
    assert metrics["policy/feasible"] == 1.0 and metrics["policy/objective"] == -7.0


def test_cma_es_is_told_lower_values_for_better_ranked_candidates(monkeypatch):
    told = []
    tell = cma.CMAEvolutionStrategy.tell

    def spy(self, solutions, function_values, *args, **kwargs):
        told.append(list(function_values))
        return tell(self, solutions, function_values, *args, **kwargs)

    monkeypatch.setattr(cma.CMAEvolutionStrategy, "tell", spy)
    opt = search(generations=4)
    record = Recorded(opt, np.random.default_rng(3))
    opt.improve(source(), CONSTRAINT)
    assert len(told) == 4
    for g, values in enumerate(told):
        s = concat(record.parts[1 + g * opt.popsize : 1 + (g + 1) * opt.popsize])
        for a in range(opt.popsize):
            for b in range(opt.popsize):
                if better(s, a, b):
                    assert values[a] < values[b], (g, s, values)


def test_each_generations_row_reports_its_best_feasible_objective_and_return_feasible_share_and_least_violation():
    opt = search(generations=8)
    record = Recorded(opt, np.random.default_rng(5))
    opt.improve(source(), CONSTRAINT)
    P, without = opt.popsize, 0
    for g, row in enumerate(opt.history):
        s = concat(record.parts[1 + g * P : 1 + (g + 1) * P])
        feasible = [i for i in range(P) if bool(s.feasible[i])]
        if feasible:
            assert row["search/best_feasible_objective"] == max(float(s.objective[i]) for i in feasible)
            assert row["search/best_feasible_return"] == max(float(s.ret[i]) for i in feasible)
        else:  # no feasible candidate: no best feasible value
            without += 1
            assert math.isnan(row["search/best_feasible_objective"])
            assert math.isnan(row["search/best_feasible_return"])
        assert row["search/feasible_share"] == len(feasible) / P
        assert row["search/least_violation"] == min(float(v) for v in s.violation)
    assert 0 < without < len(opt.history)  # the draws cover both kinds of generation


def test_a_search_with_corners_rolls_every_candidate_out_from_the_corners_and_the_drawn_starts():
    opt = search(generations=2, corners=True)
    record = Recorded(opt, np.random.default_rng(0))
    opt.improve(source(), CONSTRAINT)
    expected = torch.cat([ENV.start_grid([2, 2]), source().starts(3)])  # the 2ⁿ corners, then 3 draws
    assert len(record.starts) == 3  # the incumbent and two generations, all on the same starts
    for x0 in record.starts:
        torch.testing.assert_close(x0, expected, rtol=0, atol=0)


# --------------------------------------------------------------- the scores on a system with several barriers
CARTPOLE = CartPoleEnv(terminate_unsafe=False)
# carts at rest upright: inside the track, beyond its right end
RESTING = torch.tensor([[2.0, 0.0, 0.0, 0.0], [2.5, 0.0, 0.0, 0.0]], dtype=DT)


def cartpole_search(**kwargs) -> CMAPolicySearch:
    """A search over the cart-pole's affine policy, whose θ = 0 applies no force: a cart at rest upright stays
    where it is, so every one of the 10 steps sees the barriers' values at the start."""
    policy = functools.partial(affine_policy, reference=[2.0, 0.0, 0.0, 0.0], init="zero")
    options = {"popsize": 2, "starts": 1, "horizon": 10} | kwargs
    return CMAPolicySearch(CARTPOLE, Streams(0), policy, **options)


def cartpole_source() -> LearnedModel:
    return LearnedModel(CARTPOLE, OracleModel(CARTPOLE), 10, Streams(0).numpy("rollout_starts"))


def test_the_state_constraint_sums_every_barriers_own_margin_gap_and_a_state_is_unsafe_if_any_barrier_is():
    """h = (x + 2.4, 2.4 − x, θ_max + θ, θ_max − θ) at rest; margins (0, 0.5, 0, 0.25): per step the gaps of the
    right track barrier and the right pole barrier add up; beyond the track (x = 2.5) only h_track_right < 0."""
    opt = cartpole_search(constraint="state", margin=[0.0, 0.5, 0.0, 0.25])
    s = opt._scores(cartpole_source(), CONSTRAINT, opt.theta()[None], RESTING)
    pole_gap = 0.25 - THETA_LIMIT
    per_step = [(0.5 - 0.4) + pole_gap, (0.5 + 0.1) + pole_gap]  # x = 2.0, x = 2.5
    assert float(s.violation[0]) == pytest.approx(10 * sum(per_step), rel=1e-12)
    assert not bool(s.feasible[0])
    assert float(s.unsafe[0]) == (0 + 10) / 2  # mean over the starts of the steps with some h_j < 0
    inside = opt._scores(cartpole_source(), CONSTRAINT, opt.theta()[None], RESTING[:1])
    assert not bool(inside.feasible[0])  # one barrier inside its margin breaks the constraint
    assert float(inside.unsafe[0]) == 0.0
    edge = opt._scores(cartpole_source(), CONSTRAINT, opt.theta()[None], AT_THE_LIMIT)
    assert (
        float(edge.unsafe[0]) == (0 + 10) / 2
    )  # h = 0 on the track's end is safe, h = −0.1 beyond it is not
    loose = cartpole_search(constraint="state", margin=[0.0, 0.3, 0.0, 0.2])  # the start keeps every margin
    fine = loose._scores(cartpole_source(), CONSTRAINT, loose.theta()[None], RESTING[:1])
    assert bool(fine.feasible[0]) and float(fine.violation[0]) == 0.0


def test_the_state_constraint_holds_where_h_equals_its_margin_exactly():
    """h ≥ margin: a trajectory that sits exactly on the margin of a barrier is feasible, one just inside is not."""
    h = float(CARTPOLE.barriers[1].h(RESTING[:1])[0])  # the right track barrier at x = 2.0, all 10 steps
    for margin, feasible in ((h, True), (math.nextafter(h, math.inf), False)):
        opt = cartpole_search(constraint="state", margin=[0.0, margin, 0.0, 0.0])
        s = opt._scores(cartpole_source(), CONSTRAINT, opt.theta()[None], RESTING[:1])
        assert bool(s.feasible[0]) is feasible, margin


class Fixed:
    """A chance constraint whose c_j (3.7) is the same at every state and action: (J,) values."""

    def __init__(self, c: list[float]) -> None:
        self.c = torch.tensor(c, dtype=DT)

    def values_each(self, belief, barriers, x, u):
        return self.c.expand(len(x), -1).clone()  # (k, J)


FAILED_C = 7.0
FIXED = {  # c_j of the four barriers at every step -> the violation of one step, feasible
    "every c_j < 0": ([-1.0, -2.0, -0.5, -1.0], 0.0, True),
    "two barriers broken at once": ([0.5, 0.25, -1.0, -2.0], 0.75, False),
    "c = 0 breaks c < 0": ([-1.0, -1.0, 0.0, -1.0], 0.0, False),
    "non-finite c counts as failed_c": ([math.inf, -math.inf, math.nan, -1.0], 3 * FAILED_C, False),
}


@pytest.mark.parametrize("case", list(FIXED))
def test_the_chance_constraint_sums_the_excess_of_every_barrier_over_every_step(case):
    c, per_step, feasible = FIXED[case]
    opt = cartpole_search(constraint="chance", failed_c=FAILED_C)
    s = opt._scores(cartpole_source(), Fixed(c), opt.theta()[None], RESTING)
    assert float(s.violation[0]) == pytest.approx(2 * 10 * per_step, rel=1e-12)  # 2 starts, 10 steps each
    assert bool(s.feasible[0]) is feasible


def test_each_candidates_goal_share_steps_and_unsafe_states_are_those_of_its_own_rollouts():
    """Two candidates from three starts on a Mountain Car that ends an episode at its first unsafe state: the
    safe threshold feedback reaches the goal from every start, the energy pump enters the unsafe set and stops
    there (one unsafe state each, not the repeated state after it); steps recounted from the true system."""
    env = MountainCarEnv(integrator="semi_implicit", terminate_unsafe=True)
    src = LearnedModel(env, OracleModel(env), 100, Streams(0).numpy("rollout_starts"))
    opt = search(horizon=100)

    def laws(thetas, x, candidate):  # candidate 0 follows the threshold feedback, candidate 1 the pump
        return torch.where(candidate[:, None] == 0, threshold(x), pump(x))

    opt.policy.population_mean = laws
    x0 = torch.tensor([[-0.5, 0.0], [-0.58, 0.0], [-0.42, 0.0]], dtype=DT)
    s = opt._scores(src, CONSTRAINT, torch.zeros(2, 401, dtype=DT), x0)
    assert s.goal.tolist() == [1.0, 0.0] and s.unsafe.tolist() == [0.0, 1.0]
    steps = [float(true_rollout(env, law, x0, 100).alive.sum(0).double().mean()) for law in (threshold, pump)]
    assert s.steps.tolist() == steps and max(steps) < 100  # every rollout ends before the horizon


def gp_on(X: torch.Tensor, lengthscale: float):
    """A Mountain Car GP with the given lengthscale in both coordinates, conditioned on transitions at X (k, 2),
    each under u = −1, 0 and 1 (the data inform both columns of F, f and g)."""
    from safelearn.models.mvgp import MatrixVariateGP

    X = X.repeat_interleave(3, 0)
    U = torch.tensor([[-1.0], [0.0], [1.0]], dtype=DT).repeat(len(X) // 3, 1)
    Xdot = ENV.xdot(X, U)
    return MatrixVariateGP.from_hyperparameters(
        [lengthscale * 1.8, lengthscale * 0.14], torch.eye(2), torch.eye(2), 1e-4, X=X, U=U, Xdot=Xdot
    )


@pytest.mark.parametrize(("lengthscale", "far", "expected"), [(100.0, False, 0.0), (1e-3, True, 1.0)])
def test_the_share_of_model_steps_beyond_the_data_is_0_inside_it_and_1_far_from_it(
    lengthscale, far, expected
):
    """A GP whose lengthscales dwarf the state space has seen every state its data are near (prior share ≈ 0);
    one with lengthscales of a thousandth, conditioned far from the valley, has seen none (≈ 1)."""
    corner = torch.tensor([[0.5, 0.06]], dtype=DT) if far else torch.tensor([[-0.5, 0.0]], dtype=DT)
    src = LearnedModel(ENV, gp_on(corner, lengthscale), 40, Streams(0).numpy("rollout_starts"))
    opt = search()
    x0 = src.starts(3)
    assert opt._beyond_data(src, opt.theta(), x0) == {"policy/beyond_data": expected}
    assert "policy/beyond_data" in opt.improve(src, CONSTRAINT)


def test_the_share_beyond_the_data_is_not_reported_where_it_has_no_meaning():
    """Not for the true system, an oracle (no prior to compare with) or rollouts of draws of F (a rollout would
    take from the run's stream of draws)."""
    from safelearn.agents.sources import TrueSystem

    opt = search()
    x0 = torch.tensor([[-0.5, 0.0]], dtype=DT)
    gp = gp_on(x0, 1.0)
    sampled = LearnedModel(
        ENV, gp, 40, Streams(0).numpy("rollout_starts"), mode="sample", generator=torch.Generator()
    )
    true = TrueSystem(ENV, gp, 40, Streams(0).numpy("rollout_starts"), reset_seeds=lambda i: i)
    for src in (true, source(), sampled):
        assert opt._beyond_data(src, opt.theta(), x0) == {}


def test_the_restarts_reported_are_this_searchs_not_the_runs():
    """A first search restarts once (stuck after generation 2 of 4); the warm search after it improves at every
    generation and reports 0 restarts of its own (a count over the run would say 1)."""
    opt = search(generations=4, warm_generations=3, patience=2, warm_every=1, constraint="state")
    flat_scores(opt)
    assert opt.improve(source(), CONSTRAINT)["search/restarts"] == 1
    flat_scores(opt, improving=True)
    assert opt.improve(source(), CONSTRAINT)["search/restarts"] == 0
    assert opt._searches == 2  # the first search and its restart; the second iteration's is warm, not fresh


@pytest.mark.parametrize("trust", [None, 0.5])
def test_with_a_trust_level_a_rollout_beyond_the_gps_data_breaks_the_constraint_by_its_excess(trust):
    """A GP with lengthscales of a thousandth, conditioned far from the valley, keeps its prior everywhere the car
    goes (share ≈ 1) and predicts ẋ = 0: the car stands still and keeps h ≥ margin 0, feasible without a trust
    level. With trust 0.5 every model step breaks it, by 1 − 0.5 each: the violation is 0.5 per step and start."""
    far = torch.tensor([[0.5, 0.06]], dtype=DT)
    src = LearnedModel(ENV, gp_on(far, 1e-3), 40, Streams(0).numpy("rollout_starts"))
    opt = search(constraint="state", margin=0.0, trust=trust)
    x0 = src.starts(3)
    scores = opt._scores(src, CONSTRAINT, opt.theta()[None], x0)
    if trust is None:
        assert bool(scores.feasible[0]) and float(scores.violation[0]) == 0.0
    else:
        assert not bool(scores.feasible[0])
        assert float(scores.violation[0]) == pytest.approx(0.5 * 40 * 3, rel=1e-9)
    oracle = opt._scores(
        source(horizon=40), CONSTRAINT, opt.theta()[None], x0
    )  # no prior share: no trust region
    assert float(oracle.violation[0]) == float(
        search(constraint="state", margin=0.0)
        ._scores(source(horizon=40), CONSTRAINT, opt.theta()[None], x0)
        .violation[0]
    )
