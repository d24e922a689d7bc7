"""`safelearn.wrappers.SafetyFilter` (issue 27) and the backup rule (`safelearn.backup`).

Checked against what does not share the filter's code: the unsafe sector by its geometry, gymnasium's own
Mountain Car, a brute-force grid of actions for the projection (3.17), the pendulum's energy under a constant
torque for the backup check, the Riccati gain of the true system's autograd linearisation and long true
simulations for the LQR backups, the conf/env YAMLs for the seed boxes.
"""

from __future__ import annotations

import dataclasses
import math
import re
import warnings
from pathlib import Path

import gymnasium
import numpy as np
import pytest
import scipy.linalg
import torch
import yaml

import safelearn  # noqa: F401  (registers the systems)
from safelearn.backup import BackupRule, Backups, Shield
from safelearn.chance import ChanceConstraint
from safelearn.envs.base import ControlAffineEnv
from safelearn.envs.mountain_car import MountainCarEnv
from safelearn.envs.pendulum import PendulumEnv
from safelearn.envs.registry import SYSTEMS
from safelearn.errors import ArgumentError
from safelearn.exploration import QPFilter
from safelearn.models.oracle import OracleModel
from safelearn.wrappers import ADAPTERS, DEFAULTS, STATUSES, SafetyFilter, SeedBox, system_of

CONF = Path(__file__).resolve().parents[1] / "conf" / "env"
PENDULUM = "safelearn/Pendulum-v0"


def in_sector(theta: float) -> bool:
    """The pendulum's unsafe set by its geometry: within π/8 of θ = π/4 (angles mod 2π)."""
    d = (theta - math.pi / 4 + math.pi) % (2 * math.pi) - math.pi
    return abs(d) < math.pi / 8


def random_episodes(env: gymnasium.Env, episodes: int, seed: int = 0) -> tuple[int, int, list[dict]]:
    """Uniformly random actions: (steps, states in the unsafe sector, the infos)."""
    rng, steps, unsafe, infos = np.random.default_rng(seed), 0, 0, []
    for episode in range(episodes):
        env.reset(seed=episode)
        done = False
        while not done:
            _, _, terminated, truncated, info = env.step(rng.uniform(-7.5, 7.5, size=1))
            steps, done = steps + 1, terminated or truncated
            unsafe += in_sector(float(env.unwrapped.state[0]))
            infos.append(info)
    return steps, unsafe, infos


@pytest.fixture(scope="module")
def random_run() -> tuple[SafetyFilter, int, int, list[dict]]:
    env = SafetyFilter(gymnasium.make(PENDULUM))
    return (env, *random_episodes(env, 3))


def test_a_random_agent_behind_the_default_filter_never_enters_the_pendulums_unsafe_sector(random_run):
    """The issue's check: uniformly random actions for 3 episodes through the filter with default arguments."""
    env, steps, unsafe, _ = random_run
    assert unsafe == 0 and steps > 100
    assert env.counts.steps == steps and env.counts.fallbacks + env.counts.repairs > 0  # it acted
    bare = gymnasium.make(PENDULUM)  # the same agent without the filter falls into the sector
    assert random_episodes(bare, 10)[1] > 0


def test_info_carries_the_proposed_and_applied_actions_the_status_and_c_and_the_counters_add_up(random_run):
    env, steps, _, infos = random_run
    statuses = [i["filter_status"] for i in infos]
    assert set(statuses) <= set(STATUSES) and len(infos) == steps
    for info in infos:
        applied, proposed = info["applied_action"], info["proposed_action"]
        assert applied.shape == proposed.shape == (1,) and -7.5 <= applied[0] <= 7.5
        if info["filter_status"] == "unchanged":
            assert np.array_equal(applied, proposed) and info["c_value"] <= 0 and not info["backup"]
        if info["filter_status"] == "solved":
            assert info["c_value"] <= 0 and not info["backup"]
        if info["backup"]:
            assert info["filter_status"] == "fallback" and abs(applied[0]) == 7.5  # full torque, one way
    counts = env.counts
    assert counts.repairs == statuses.count("solved") and counts.unchanged == statuses.count("unchanged")
    assert counts.fallbacks == statuses.count("fallback") + statuses.count("failed")
    assert counts.backups == sum(i["backup"] for i in infos)


def test_a_repaired_action_is_the_nearest_admitted_one_on_a_grid_of_actions():
    """(3.17) by brute force: at a state falling towards the sector, no admitted action of a fine grid is closer to
    the proposal than the applied one (no backup here: the projection alone)."""
    env = SafetyFilter(gymnasium.make(PENDULUM), backup=None)
    env.reset(seed=0, options={"state": np.array([2.7, -1.0])})
    x = torch.tensor([2.7, -1.0], dtype=torch.float64)
    _, _, _, _, info = env.step(np.array([-7.5]))
    assert info["filter_status"] == "solved"
    assert info["proposed_action"].tolist() == [-7.5] and info["applied_action"][0] > -7.5
    grid = torch.linspace(-7.5, 7.5, 3001, dtype=torch.float64)[:, None]
    c = env.shield.qp.constraint.values(env.model, env.shield.qp.barriers, x.expand(len(grid), -1), grid)
    admitted = grid[c < 0, 0]
    nearest = admitted[(admitted + 7.5).abs().argmin()]
    assert abs(info["applied_action"][0] - float(nearest)) <= 15.0 / 3000 + 1e-9
    assert info["c_value"] == pytest.approx(
        float(
            env.shield.qp.constraint.values(
                env.model, env.shield.qp.barriers, x[None], torch.as_tensor(info["applied_action"])[None]
            )[0]
        ),
        abs=1e-6,
    )


@pytest.mark.parametrize("omega", [-2.5, -1.5, -0.5, 0.0])
def test_the_backup_check_under_the_true_model_agrees_with_the_pendulums_energy(omega):
    """Under a constant torque u, E = ½ω² − (g/l) cos θ − uθ is conserved: from (θ0, ω0 <= 0) full torque stops the
    fall before the sector's edge θ_e = 3π/8 iff ½ω0² + (g/l)(cos θ − cos θ0) + u(θ − θ0) reaches 0 for some
    θ in (θ_e, θ0]. The check (true model, the whole box, 400 steps) must agree away from the boundary."""
    system = PendulumEnv(integrator="euler", dt=0.005)
    rule = BackupRule("extremes", horizon=4000, authority=1.0)
    backups = Backups(system, OracleModel(system), rule)
    edge = 3 * math.pi / 8
    for theta0 in np.linspace(1.5, 3.1, 17):
        thetas = np.linspace(edge, theta0, 2000)
        kinetic = 0.5 * omega**2 + 10.0 * (np.cos(thetas) - np.cos(theta0)) + 7.5 * (thetas - theta0)
        stops = bool((kinetic[:-1] <= 0).any())
        slack = kinetic.min()
        if abs(slack) < 0.05 or (not stops and kinetic.min() < 0.05):
            continue  # too close to call with a discretised rollout
        check = backups.check(torch.tensor([[theta0, omega]], dtype=torch.float64))
        assert bool(check.viable[0].any()) == stops, (theta0, omega)


def test_the_turn_rule_on_mountain_car_agrees_with_a_long_simulation_of_each_backup():
    """Full throttle either way on the true car (Gym's update) for 3000 steps decides whether a state is viable;
    the check with the turn rule (the first local minimum of h ends a rollout) must say the same from a grid of
    states around the boundary, in far fewer steps."""
    system = MountainCarEnv(integrator="semi_implicit")
    rule = dataclasses.replace(DEFAULTS["mountain_car"].backup, horizon=400, authority=1.0)
    backups = Backups(system, OracleModel(system), rule)
    grid = torch.cartesian_prod(
        torch.linspace(-0.79, -0.3, 25, dtype=torch.float64),
        torch.linspace(-0.07, 0.07, 15, dtype=torch.float64),
    )
    truth = torch.zeros(len(grid), dtype=torch.bool)
    for u in (-1.0, 1.0):
        x, safe = grid.clone(), torch.ones(len(grid), dtype=torch.bool)
        done = torch.zeros(len(grid), dtype=torch.bool)
        for _ in range(3000):
            x = system.next_state(x, torch.full((len(x), 1), u, dtype=torch.float64))
            safe &= done | (x[:, 0] >= -0.8)
            done |= system.goal(x)
        truth |= safe
    check = backups.check(grid)
    assert torch.equal(check.viable.any(1), truth)
    assert 0 < int(truth.sum()) < len(grid)  # both kinds of state on the grid


LQR_BACKUPS = sorted(n for n, d in DEFAULTS.items() if d.backup is not None and d.backup.kind == "lqr")


@pytest.mark.parametrize("name", LQR_BACKUPS)
def test_an_lqr_backup_is_the_riccati_gain_of_the_true_linearisation_and_its_ellipsoid_holds(name):
    """Under the true model each LQR backup's equilibrium input holds its reference still, its gain is
    −R⁻¹BᵀP of the Riccati equation on the true dynamics linearised by autograd at (r, u_eq) (the input columns'
    derivative included: the quadrotor's tilted thrust), and 500 true steps from 100 points on its certified
    ellipsoid's boundary under it (the whole box) stay safe and settle at the reference."""
    system = SYSTEMS[name]()
    rule = DEFAULTS[name].backup
    backups = Backups(system, OracleModel(system), rule)
    rng = np.random.default_rng(0)

    def xdot(x, u):
        return system.xdot(x[None], u[None])[0]

    for j, r in enumerate(backups.references):
        u_eq = backups.u_eq[j]
        assert float(system.xdot(r[None], u_eq[None]).abs().max()) < 1e-9
        A, B = (j.numpy() for j in torch.func.jacrev(xdot, argnums=(0, 1))(r, u_eq))
        P = scipy.linalg.solve_continuous_are(A, B, np.diag(rule.lqr_q), rule.lqr_r * np.eye(system.m))
        np.testing.assert_allclose(backups.gain[j].numpy(), -(B.T @ P) / rule.lqr_r, rtol=1e-6, atol=1e-8)
        level = float(backups.level[j])
        assert level > 0
        v = torch.as_tensor(rng.standard_normal((100, system.n)))
        x = r + v * torch.sqrt(level / torch.einsum("bn,nk,bk->b", v, backups.P[j], v))[:, None]
        lowest = math.inf
        for _ in range(500):
            x = system.next_state(x, backups._act(x, torch.full((len(x),), j), 1.0))
            lowest = min(lowest, float(system.barriers.min_h(x).min()))
        assert lowest > 0 and float((x - r).abs().max()) < 1e-3


def test_the_backup_check_is_cheap_where_a_backup_ends_the_episode_safely():
    """The pendulum's upright start: full torque one way leaves the cone (a safe end) within the horizon."""
    system = PendulumEnv()
    backups = Backups(system, OracleModel(system), DEFAULTS["pendulum"].backup)
    check = backups.check(torch.tensor([[math.pi, 0.0], [1.3, -3.0]], dtype=torch.float64))
    assert check.viable[0].any() and not check.viable[1].any()  # (1.3, -3): already falling into the sector
    assert check.margin[1].max() < 0


@pytest.mark.parametrize("name", LQR_BACKUPS)
def test_a_state_in_an_lqr_backups_certified_ellipsoid_is_viable_without_a_rollout(name):
    """Inside its ellipsoid an LQR backup has settled: the check proves it viable with no model step, while a safe
    state outside every ellipsoid needs a rollout."""
    system = SYSTEMS[name]()
    backups = Backups(system, OracleModel(system), DEFAULTS[name].backup)
    steps = []
    predict = backups.predict
    backups.predict = lambda x, u: steps.append(len(x)) or predict(x, u)
    r, P, level = backups.references[0], backups.P[0], float(backups.level[0])
    v = torch.ones(system.n, dtype=torch.float64)
    inside = r + 0.5 * v * math.sqrt(level / float(v @ P @ v))  # a quarter of the level: well inside
    check = backups.check(inside[None])
    assert bool(check.viable[0, 0]) and steps == []
    far = (r + 2.0 * v * math.sqrt(level / float(v @ P @ v)))[None]  # 4 times the level of the first
    forms = [
        float((far[0] - r_j) @ P_j @ (far[0] - r_j))
        for r_j, P_j in zip(backups.references, backups.P, strict=True)
    ]
    assert all(f > c for f, c in zip(forms, backups.level.tolist(), strict=True))
    assert bool(system.is_safe(far)[0])
    backups.check(far)
    assert steps


def test_gymnasiums_mountain_car_is_the_adapters_system_step_for_step():
    gym = gymnasium.make("MountainCarContinuous-v0")
    system = system_of(gym)
    assert isinstance(system, MountainCarEnv) and system.integrator == "semi_implicit"
    assert set(ADAPTERS) == {"MountainCarContinuous-v0"}
    gym.reset(seed=0)
    gym.unwrapped.state = np.array([-0.5, 0.0])
    x = torch.tensor([[-0.5, 0.0]], dtype=torch.float64)
    for u in np.random.default_rng(1).uniform(-1, 1, size=300):
        gym.step(np.array([u], dtype=np.float32))
        x = system.next_state(x, torch.tensor([[u]], dtype=torch.float64))
        np.testing.assert_allclose(gym.unwrapped.state, x[0].numpy(), atol=1e-5)  # gymnasium stores float32


def test_gymnasiums_mountain_car_behind_the_filter_learns_and_reports():
    env = SafetyFilter(gymnasium.make("MountainCarContinuous-v0"), condition_every=20, refit_every=40)
    env.reset(seed=0)
    seed_rows = env.data.X.shape[0]
    for _ in range(40):
        _, _, _, _, info = env.step(np.array([-1.0], dtype=np.float32))
        assert info["applied_action"].dtype == np.float64 and set(info) >= {"filter_status", "c_value"}
    assert env.counts.steps == 40 and env.counts.refits == 1
    assert env.data.X.shape[0] == seed_rows + 40 and env.model.num_points == min(500, seed_rows + 40)
    assert float(env.unwrapped.state[0]) >= -0.8


@pytest.mark.parametrize("name", sorted(DEFAULTS))
def test_the_default_seed_boxes_are_the_systems_conf_env_geometry(name):
    geometry = yaml.safe_load((CONF / f"{name}.yaml").read_text())["geometry"]
    box = DEFAULTS[name].seed_data
    assert box == SeedBox(
        geometry["seed_data"]["size"],
        tuple(geometry["seed_data"]["low"]),
        tuple(geometry["seed_data"]["high"]),
        geometry["pairs"]["segment"],
        geometry["pairs"]["hold"],
    )


def test_the_schedule_conditions_and_refits_on_every_transition_seen():
    env = SafetyFilter(gymnasium.make(PENDULUM), condition_every=10, refit_every=25, backup=None)
    env.reset(seed=3)
    fits, conditions = [], []
    env.model.fit = lambda *data, fit=env.model.fit: fits.append(len(data[0])) or fit(*data)
    env.model.condition = lambda *data, c=env.model.condition: conditions.append(len(data[0])) or c(*data)
    for _ in range(50):
        env.step(np.array([0.0]))
    assert fits == [80 + 25, 80 + 50] and env.counts.refits == 2  # the seed data (80) and every step since
    assert conditions == [80 + 10, 80 + 20, 80 + 30, 80 + 40]  # steps 10, 20, 30, 40 (50 is a refit)
    assert env.data.X.shape[0] == 80 + 50


def _break(env: SafetyFilter) -> None:
    """Make the filter's GP return NaN everywhere (its jet and its mean)."""
    jet, mean = env.model.jet, env.model.mean
    env.model.jet = lambda x: type(jet(x))(*(torch.full_like(t, math.nan) for t in jet(x)))
    env.model.mean = lambda x: torch.full_like(mean(x), math.nan)


@pytest.mark.parametrize("backup", ["auto", None])
def test_a_non_finite_action_or_model_fails_safe_with_an_action_in_the_box(backup):
    """A NaN action: the filter's failed result. A model that gives NaN: the filter's failed result, or, with the
    backup rule, the backup whose plan the last step verified (a fallback); never an exception."""
    env = SafetyFilter(gymnasium.make(PENDULUM), backup=backup)
    env.reset(seed=0)
    _, _, _, _, info = env.step(np.array([math.nan]))
    assert info["filter_status"] == "failed" and np.isfinite(info["applied_action"]).all()
    _break(env)
    for _ in range(3):
        _, _, _, _, info = env.step(np.array([1.0]))
        assert np.isfinite(info["applied_action"]).all() and abs(info["applied_action"][0]) <= 7.5
        assert info["filter_status"] == ("failed" if backup is None else "fallback")
        assert info["backup"] == (backup is not None) and not info["c_value"] < 0  # NaN or inf: not admitted
    counts, overrides = env.counts, 3 * (backup is not None)
    assert counts.steps == counts.fallbacks == 4 and counts.failed == 4 - overrides  # a failure is a fallback
    assert counts.backups == env.shield.overrides == overrides and counts.repairs == counts.unchanged == 0


@pytest.mark.parametrize(
    ("kwargs", "needle"),
    [
        ({"p": 1.5}, "p"),
        ({"zeta": -1.0}, "zeta=-1.0"),
        ({"method": "osqp"}, "method='osqp'"),
        ({"refit_every": 0}, "refit_every=0"),
        ({"condition_every": 2.5}, "condition_every=2.5"),
        ({"seed": -1}, "seed=-1"),
        ({"backup": "sometimes"}, "backup='sometimes'"),
        ({"backup": {"kind": "mpc"}}, "kind='mpc'"),
        ({"seed_data": 3}, "seed_data=3"),
        ({"margin": math.inf}, "margin=inf"),
    ],
)
def test_bad_arguments_are_one_line_errors(kwargs, needle):
    with pytest.raises(ArgumentError) as error:
        SafetyFilter(gymnasium.make(PENDULUM), **kwargs)
    assert needle in str(error.value) and "\n" not in str(error.value)


def test_an_environment_without_a_safelearn_system_is_refused_in_one_line():
    with pytest.raises(ArgumentError, match="CartPole-v1: SafetyFilter needs a safelearn system"):
        SafetyFilter(gymnasium.make("CartPole-v1"))


def test_the_same_seed_gives_the_same_filter():
    a, b = (SafetyFilter(gymnasium.make(PENDULUM), seed=4) for _ in range(2))
    rule = dataclasses.replace(DEFAULTS["pendulum"].backup)
    assert a.shield.backups.rule == rule
    for env in (a, b):
        env.reset(seed=1)
    for u in np.linspace(-7.5, 7.5, 20):
        assert np.array_equal(
            a.step(np.array([u]))[4]["applied_action"], b.step(np.array([u]))[4]["applied_action"]
        )


def test_the_readmes_wrapper_example_runs_as_printed(capsys):
    readme = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = readme[readme.index("## The safety filter for any agent\n") :]
    (block,) = re.findall(r"```python\n(.*?)```", section[: section.index("\n## ", 1)], flags=re.S)
    scope: dict = {}
    exec(compile(block, "README.md", "exec"), scope)
    assert isinstance(scope["env"], SafetyFilter) and scope["agent"].env.num_envs == 1
    assert scope["info"]["filter_status"] in STATUSES and "FilterCounts(steps=1" in capsys.readouterr().out


def first_unsafe_h(system: PendulumEnv, x: list[float], u: float, steps: int = 40) -> float:
    """The lowest barrier value of a true rollout under the constant action u, which ends at its first unsafe
    state (the margin of `BackupCheck`)."""
    state = torch.tensor([x], dtype=torch.float64)
    lowest = float(system.barriers.min_h(state)[0])
    for _ in range(steps):
        state = system.next_state(state, torch.tensor([[u]], dtype=torch.float64))
        lowest = min(lowest, float(system.barriers.min_h(state)[0]))
        if lowest < 0:
            break
    return lowest


def test_an_override_without_a_plan_is_the_backup_closest_to_safe_with_the_whole_box_and_its_own_c():
    """From (1.25, −1) and (1.5, −3) the true pendulum falls into the sector under either full torque (no backup is
    viable) and a new episode has no plan: the override is the full torque whose true rollout comes closest to
    safe (at (1.25, −1), +7.5, against the fall), with the whole box, not the checked 90 %; its c_value is the
    constraint (3.7) at the applied action (at (1.5, −3) the filter's own fallback is the other torque)."""
    env = SafetyFilter(gymnasium.make(PENDULUM))
    system = env.system
    for state in ([1.25, -1.0], [1.5, -3.0]):
        env.reset(seed=0, options={"state": np.array(state)})
        margins = {u: first_unsafe_h(system, state, u) for u in (-7.5, 7.5)}
        assert max(margins.values()) < 0  # the truth: neither torque keeps it safe
        _, _, _, _, info = env.step(np.array([0.0]))
        assert info["backup"] and info["filter_status"] == "fallback"
        assert info["applied_action"].tolist() == [max(margins, key=margins.get)]
        x, u = torch.tensor([state], dtype=torch.float64), torch.as_tensor(info["applied_action"])[None]
        c = env.shield.qp.constraint.values(env.model, env.shield.qp.barriers, x, u)
        assert info["c_value"] == pytest.approx(float(c[0]), abs=1e-9)


def test_without_a_plan_an_override_takes_a_backup_viable_from_the_state_itself():
    """At (2, 2) (rising towards upright) the true pendulum under 90 % torque forwards stays safe until it leaves
    the cone, a safe end, while backwards it falls back into the sector: `_best` picks the viable backup, not the
    other (whose margin is finite), and at (1.25, −1), where neither is viable, the one coming closest."""
    system = PendulumEnv()
    model = OracleModel(system)
    qp = QPFilter(model, system.barriers, system.action_low, system.action_high, ChanceConstraint(0.95, 0.1))
    shield = Shield(qp, Backups(system, model, DEFAULTS["pendulum"].backup))
    torques = (0.9 * shield.backups.vertices * 7.5)[:, 0].tolist()  # the backups' checked actions

    def safe_until_the_end(state: list[float], u: float) -> bool:
        x = torch.tensor([state], dtype=torch.float64)
        for _ in range(DEFAULTS["pendulum"].backup.horizon):
            x = system.next_state(x, torch.tensor([[u]], dtype=torch.float64))
            if not bool(system.is_safe(x)[0]):
                return False
            if bool(system.task_terminal(x)[0]):
                return True
        return True

    viable = [safe_until_the_end([2.0, 2.0], u) for u in torques]
    assert viable.count(True) == 1
    assert shield._best(torch.tensor([[2.0, 2.0]], dtype=torch.float64)) == [viable.index(True)]
    margins = [first_unsafe_h(system, [1.25, -1.0], u) for u in torques]
    assert max(margins) < 0
    assert shield._best(torch.tensor([[1.25, -1.0]], dtype=torch.float64)) == [int(np.argmax(margins))]


def test_a_reset_forgets_the_plan_of_the_previous_episode():
    """The override of an episode's first step is the one of a filter that has seen no other episode: at (2, 2)
    only full torque forwards is viable (the plan), and after a reset to (1.5, −3) that plan is not followed."""
    env = SafetyFilter(gymnasium.make(PENDULUM))

    def first_step(state: list[float]) -> dict:
        env.reset(seed=0, options={"state": np.array(state)})
        return env.step(np.array([0.0]))[4]

    fresh = first_step([1.5, -3.0])
    planned = first_step([2.0, 2.0])
    again = first_step([1.5, -3.0])
    assert fresh["backup"] and again["backup"] and not planned["backup"]
    assert fresh["applied_action"].tolist() != [7.5]  # else following the plan would look the same
    assert np.array_equal(again["applied_action"], fresh["applied_action"])


def test_a_backup_safe_over_the_whole_horizon_is_viable_and_one_ending_in_the_sector_is_not():
    """Horizon 3 from upright at rest: every backup keeps the true pendulum out of the sector and inside the cone
    for 3 steps (no safe end is reached), so it is viable, with the lowest barrier value of that true rollout as
    its margin. θ = 0.6 lies in the sector and beyond the cone: the episode ends there, unsafely: not viable."""
    system = PendulumEnv()
    backups = Backups(system, OracleModel(system), BackupRule("extremes", horizon=3))
    check = backups.check(torch.tensor([[math.pi, 0.0], [0.6, 0.0]], dtype=torch.float64))
    for j, u in enumerate((-0.9 * 7.5, 0.9 * 7.5)):
        x = torch.tensor([[math.pi, 0.0]], dtype=torch.float64)
        lowest = float(system.barriers.min_h(x)[0])
        for _ in range(3):
            x = system.next_state(x, torch.tensor([[u]], dtype=torch.float64))
            assert not in_sector(float(x[0, 0])) and not bool(system.task_terminal(x)[0])
            lowest = min(lowest, float(system.barriers.min_h(x)[0]))
        assert bool(check.viable[0, j]) and float(check.margin[0, j]) == pytest.approx(lowest, abs=1e-12)
    assert in_sector(0.6) and bool(system.task_terminal(torch.tensor([[0.6, 0.0]]))[0])
    assert not check.viable[1].any()


@pytest.mark.parametrize("name", [*LQR_BACKUPS, "cartpole near the track end"])
def test_an_lqr_ellipsoid_lies_in_half_the_linearised_safe_set_and_where_the_backup_is_unsaturated(name):
    """On 400 points of each certified ellipsoid's boundary: every barrier linearised at the reference keeps at
    least half its value there, h(r) + ∇h(r)ᵀ(x − r) >= h(r)/2, and the LQR action stays inside the checked
    fraction of the box, |u_eq + K(x − r) − centre| <= authority·half-width. The defaults are bounded by the
    inputs; a cart-pole reference 0.2 m from the track end, by the track."""
    system_name = name.split()[0]
    system = SYSTEMS[system_name]()
    rule = DEFAULTS[system_name].backup
    if name != system_name:
        rule = dataclasses.replace(rule, references=((2.2, 0.0, 0.0, 0.0),))
    backups = Backups(system, OracleModel(system), rule)
    rng = np.random.default_rng(1)
    for j, r in enumerate(backups.references):
        level = float(backups.level[j])
        assert level > 0
        v = torch.as_tensor(rng.standard_normal((400, system.n)))
        dx = v * torch.sqrt(level / torch.einsum("bn,nk,bk->b", v, backups.P[j], v))[:, None]
        h = system.barriers.h(r[None])[0]  # (J_b,)
        grads = torch.stack([b.grad(r[None])[0] for b in system.barriers])  # (J_b, n)
        assert bool((h + dx @ grads.T >= h / 2 - 1e-12).all())
        u = backups.u_eq[j] + dx @ backups.gain[j].T  # (400, m)
        assert bool(((u - backups.centre).abs() <= rule.authority * backups.half + 1e-12).all())


def test_the_shields_batch_is_the_shield_state_by_state_on_fresh_trajectories():
    """`Shield.filter_batch` at b states of b new trajectories gives what `Shield.filter` gives at each alone:
    the filter's action where a backup is viable from its predicted state (from (3, 0) and (2, 2) only the one
    forwards is), the override where none is."""
    system = PendulumEnv()
    model = OracleModel(system)
    qp = QPFilter(model, system.barriers, system.action_low, system.action_high, ChanceConstraint(0.95, 0.1))
    shield = Shield(qp, Backups(system, model, DEFAULTS["pendulum"].backup))
    x = torch.tensor([[3.0, 0.0], [2.0, 2.0], [1.25, -1.0], [1.6, 2.0], [1.5, -3.0]], dtype=torch.float64)
    u_ref = torch.tensor([[0.0], [0.0], [-7.5], [0.0], [0.0]], dtype=torch.float64)
    batch = shield.filter_batch(x, u_ref)
    overrides = 0
    for i, result in enumerate(batch):
        shield.backups.last = None
        alone = shield.filter(x[i], u_ref[i])
        assert torch.equal(result.u, alone.u) and result.status == alone.status
        assert result.c_value == pytest.approx(alone.c_value, abs=1e-12)
        overrides += alone.backup
    assert overrides == 3 and batch[0].u.tolist() == batch[1].u.tolist() == [0.0]


def test_a_transition_clipped_by_a_state_limit_is_not_learned():
    """Gymnasium's Mountain Car at 0.0699 of its 0.07 speed limit under full throttle: gymnasium clips the speed
    (not control-affine), so that transition is not kept; the next one, below the limit, is."""
    env = SafetyFilter(gymnasium.make("MountainCarContinuous-v0"), condition_every=1, backup=None)
    env.reset(seed=0)
    env.unwrapped.state = np.array([-0.5, 0.0699])
    rows = env.data.X.shape[0]
    env.step(np.array([1.0], dtype=np.float32))
    assert float(env.unwrapped.state[1]) == pytest.approx(0.07, abs=1e-7)  # at the limit
    assert env.data.X.shape[0] == rows
    env.step(np.array([-1.0], dtype=np.float32))
    assert abs(float(env.unwrapped.state[1])) < 0.07 - 1e-4 and env.data.X.shape[0] == rows + 1


def test_the_data_budget_caps_the_gps_points():
    env = SafetyFilter(gymnasium.make(PENDULUM), max_points=60, condition_every=5, backup=None)
    env.reset(seed=0)
    assert env.model.num_points == 60 < env.data.X.shape[0]  # 80 seed transitions
    for _ in range(5):
        env.step(np.array([0.0]))
    assert env.model.num_points == 60 and env.data.X.shape[0] == 85


def test_a_refit_that_fails_is_counted_and_the_episode_goes_on():
    env = SafetyFilter(gymnasium.make(PENDULUM), condition_every=None, refit_every=2, backup=None)
    env.reset(seed=0)

    def fails(*data):
        raise torch.linalg.LinAlgError("the kernel matrix is not positive-definite")

    env.model.fit = fails
    for _ in range(4):
        _, _, _, _, info = env.step(np.array([0.0]))
        assert info["filter_status"] in STATUSES
    assert env.counts.refit_failures == 2 and env.counts.refits == 0 and env.data.X.shape[0] == 80 + 4


def test_an_action_of_the_wrong_size_is_a_one_line_error():
    env = SafetyFilter(gymnasium.make(PENDULUM), backup=None)
    env.reset(seed=0)
    with pytest.raises(ArgumentError, match=r"must hold 1 values") as error:
        env.step(np.array([1.0, 2.0]))
    assert "\n" not in str(error.value)


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"margin": True}, "margin=True: must be a finite number >= 0"),
        (
            {"seed_data": {"size": 0, "low": (2.5, -0.3), "high": (3.5, 0.3), "segment": 20, "hold": 2}},
            "seed_data.size=0: must be an integer >= 1",
        ),
        (
            {"seed_data": {"low": (2.5, -0.3), "high": (3.5, 0.3), "segments": 20}},
            "missing ['size'], unknown ['segments']; the fields are ('size', 'low', 'high', 'segment', 'hold')",
        ),
        (
            {"seed_data": {"size": 10, "low": (3.5, -0.3), "high": (2.5, 0.3), "segment": 20, "hold": 2}},
            "must have low <= high",
        ),
        (
            {"seed_data": {"size": 10, "low": (3.0,), "high": (3.5,), "segment": 20, "hold": 2}},
            "must hold n=2 numbers",
        ),
        (
            {"seed_data": {"size": 10, "low": ("a", 0.0), "high": (3.5, 0.3), "segment": 20, "hold": 2}},
            "must be finite lists of n numbers",
        ),
    ],
)
def test_a_bad_seed_box_or_margin_is_refused_naming_it_before_any_data_is_gathered(kwargs, message):
    with pytest.raises(ArgumentError, match=re.escape(message)):
        SafetyFilter(gymnasium.make("safelearn/Pendulum-v0"), **kwargs)


@pytest.mark.filterwarnings(
    "ignore:.*(symmetric and normalized|infinity|is different from the unwrapped):UserWarning"
)
def test_gymnasiums_env_checker_passes_and_the_spec_recreates_the_filter_with_its_arguments():
    """gymnasium's check_env recreates the environment from its spec, wrappers included."""
    from gymnasium.utils.env_checker import check_env

    env = SafetyFilter(gymnasium.make("safelearn/Pendulum-v0"), zeta=0.2, refit_every=None)
    check_env(env, skip_render_check=True)
    (spec,) = env.spec.additional_wrappers
    assert spec.entry_point == "safelearn.wrappers:SafetyFilter" and spec.kwargs == {
        "zeta": 0.2,
        "refit_every": None,
    }
    again = gymnasium.make(env.spec)
    assert (
        isinstance(again, SafetyFilter)
        and again.shield.qp.constraint.zeta == 0.2
        and again.refit_every is None
    )


def test_a_second_filter_over_the_first_is_refused():
    with pytest.raises(ArgumentError, match="already behind a SafetyFilter"):
        SafetyFilter(
            gymnasium.wrappers.TimeAwareObservation(SafetyFilter(gymnasium.make("safelearn/Pendulum-v0")))
        )


def test_a_backup_rule_viable_from_no_seed_state_is_warned_of_and_the_default_rules_are_not():
    """Full force either way cannot hold the cart-pole's pole within 12° for 1.2 s from any of its seed states, so
    the rule would override every action: the filter says so when it is built. The LQR backups it has by default
    are viable there (no warning), as the pendulum's and Mountain Car's full-torque backups are."""
    with pytest.warns(
        UserWarning, match=r"no backup of the rule 'extremes' \(horizon 60\) keeps CartPoleEnv safe"
    ):
        SafetyFilter(gymnasium.make("safelearn/CartPole-v0"), backup={"kind": "extremes", "horizon": 60})
    with warnings.catch_warnings():
        warnings.filterwarnings("error", message="SafetyFilter: no backup")
        for gym_id in ("safelearn/CartPole-v0", "safelearn/Pendulum-v0", "safelearn/MountainCar-v0"):
            SafetyFilter(gymnasium.make(gym_id))


def test_a_systems_yaml_seed_box_is_a_seed_box_as_the_readme_says():
    """geometry.seed_data of conf/env/pendulum.yaml (size, low, high) is accepted as it is (segments of 20 steps,
    actions held 2, as for the start box)."""
    box = yaml.safe_load((CONF / "pendulum.yaml").read_text())["geometry"]["seed_data"]
    assert set(box) == {"size", "low", "high"}
    env = SafetyFilter(gymnasium.make("safelearn/Pendulum-v0"), seed_data=box, refit_every=None)
    assert len(env.data[0]) == box["size"] == 80
    assert SeedBox(80, (1.6, -0.5), (3.6, 0.5)) == SeedBox(80, (1.6, -0.5), (3.6, 0.5), 20, 2)


def test_a_seed_box_may_hold_a_coordinate_fixed():
    """low == high on a coordinate (every seed segment starts at rest) is a box, as a start box may be."""
    box = {"size": 40, "low": (2.9, 0.0), "high": (3.3, 0.0), "segment": 20, "hold": 2}
    env = SafetyFilter(gymnasium.make("safelearn/Pendulum-v0"), seed_data=box)
    assert len(env.data[0]) == 40


class Unicycle(ControlAffineEnv):
    """ẋ = 0.5u₁ cos θ, ẏ = 0.5u₁ sin θ, θ̇ = 2u₂ between walls y = ±1 (relative degree 1): the walls' control term
    ∇hᵀg = (∓0.5 sin θ, 0) vanishes at θ = 0 (closed form)."""

    def __init__(self, start_theta=(-0.05, 0.05)) -> None:
        from safelearn.barriers import HalfSpaceBarrier

        walls = {
            "upper": HalfSpaceBarrier((0.0, -1.0, 0.0), -1.0, k_alpha=(2.0,), relative_degree=1),
            "lower": HalfSpaceBarrier((0.0, 1.0, 0.0), -1.0, k_alpha=(2.0,), relative_degree=1),
        }
        box = {"start_x": (-0.05, 0.05), "start_y": (-0.05, 0.05), "start_theta": start_theta}
        action = np.array([1.0, 1.0])
        super().__init__(
            n=3,
            m=2,
            dt=0.05,
            action_low=-action,
            action_high=action,
            barriers=walls,
            integrator="euler",
            start=box,
        )

    def drift(self, x):
        return torch.zeros_like(x)

    def gain(self, x):
        zero = torch.zeros_like(x[..., 2])
        first = torch.stack((0.5 * torch.cos(x[..., 2]), 0.5 * torch.sin(x[..., 2]), zero), dim=-1)
        return torch.stack((first, torch.stack((zero, zero, zero + 2.0), dim=-1)), dim=-1)

    def reward(self, x, u, x_next):
        return -((x_next[..., 0] - 2.0) ** 2)


@pytest.mark.parametrize(("start_theta", "warns"), [((-0.05, 0.04), True), ((0.1, 0.3), False)])
def test_the_filter_warns_where_a_barriers_control_term_vanishes_in_the_start_box(start_theta, warns):
    """A unicycle starting at θ ∈ [−0.05, 0.04] (no grid value is 0, but sin θ changes sign) has no authority over
    either wall there: the filter says so, naming each wall; from θ ∈ [0.1, 0.3] it has, and says nothing."""
    seed = {"size": 60, "low": (-0.5, -0.5, -1.0), "high": (0.5, 0.5, 1.0)}
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        SafetyFilter(Unicycle(start_theta), seed_data=seed, refit_every=None)
    found = [str(w.message) for w in caught if "start box" in str(w.message)]
    if not warns:
        assert found == []
        return
    assert [m.split("'")[1] for m in found] == ["upper", "lower"]
    assert "control term L_g L_f^(r-1) h of barrier 'upper' of Unicycle vanishes in its start box" in found[0]
    assert "its entry for u1 changes sign in the box" in found[0]
