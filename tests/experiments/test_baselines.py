"""The SB3 baselines (issues 16, 27): the cost wrapper, the start-grid evaluation through the library's
`evaluate_policy` (against gymnasium's own environments stepped by hand), the first safe success, tiny runs end to
end (one behind the safety filter), what each variant trains on, the evaluation schedule, the job order, the config
checks, and the REPORT section: its table column by column from synthetic runs that succeed unsafely, safely or
never, its sentences, the project's rows beside it, the filter's columns, and a run's summary and outcome line."""

from __future__ import annotations

import math
import re
import shutil
import tempfile
from pathlib import Path
from types import SimpleNamespace

import gymnasium
import numpy as np
import pandas as pd
import pytest
import scipy.linalg
import torch
from stable_baselines3 import PPO
from stable_baselines3.common.vec_env import DummyVecEnv, VecNormalize

from experiments.app import store
from experiments.baselines import job, train
from experiments.baselines import report as baselines_report
from experiments.baselines.config import SystemSpec, load, validate
from experiments.baselines.evaluate import (
    Check,
    Checkpoint,
    GridEvaluator,
    SB3Actor,
    first_safe_success,
    first_success,
)
from experiments.baselines.wrappers import SafetyCost, SafetyCounts
from experiments.errors import ConfigError
from experiments.report.rl import row_label
from safelearn.agents.episodes import Evaluation
from safelearn.exploration.qp_filter import QPResult
from safelearn.wrappers import SafetyFilter

RESULTS = Path(__file__).resolve().parents[2] / "results"
SAFE = lambda o: np.where((o[:, 1] > 0) | (o[:, 0] < -0.65), 1.0, -1.0)[:, None]  # noqa: E731
PUMP = lambda o: np.where(o[:, 1] >= 0, 1.0, -1.0)[:, None]  # noqa: E731


class Actor:
    """A numpy feedback (b, n) -> (b, m) as the library's actor (``mean_action`` on tensors)."""

    def __init__(self, policy):
        self.policy = policy

    def mean_action(self, x: torch.Tensor) -> torch.Tensor:
        return torch.as_tensor(self.policy(x.numpy()), dtype=torch.float64)


@pytest.fixture(scope="module")
def specs() -> dict[str, SystemSpec]:
    cfg = load([])
    return {name: SystemSpec.from_config(cfg, name) for name in cfg.systems}


def _evaluator(spec: SystemSpec) -> GridEvaluator:
    ref = spec.reference()
    return GridEvaluator(ref, spec.starts(), ref.max_episode_steps, spec.success_return, spec.hold)


def _at(env: gymnasium.Env, state: list[float]) -> None:
    env.reset(seed=0)
    env.unwrapped.state = np.array(state)


def test_penalty_wrapper_subtracts_the_weight_per_unsafe_step_and_counts_it(specs):
    """By hand (Gym's update): from x = (-0.79, -0.02) under u = -1, v' = -0.02 - 0.0015 - 0.0025 cos(-2.37) =
    -0.019707, x1' = -0.809707 < -0.8: unsafe, reward -0.1 u² - 2 = -2.1. From (-0.5, 0) under u = 0: x1' =
    -0.5 + 0.0025 cos(-1.5) = -0.499823, safe, reward 0. Two wrappers share one counter."""
    barrier = specs["mountain_car"].reference().barriers
    counts = SafetyCounts()
    envs = [SafetyCost(gymnasium.make("MountainCarContinuous-v0"), barrier, 2.0, counts) for _ in range(2)]
    _at(envs[0], [-0.79, -0.02])
    _, reward, _, _, info = envs[0].step(np.array([-1.0]))
    assert info["unsafe"] and reward == pytest.approx(-2.1, abs=1e-12)
    assert info["h"] == pytest.approx(-0.8097065 + 0.8, abs=2e-6)
    _at(envs[1], [-0.5, 0.0])
    _, reward, _, _, info = envs[1].step(np.array([0.0]))
    assert not info["unsafe"] and reward == 0.0
    assert (counts.steps, counts.unsafe, counts.penalty) == (2, 1, 2.0)
    unconstrained = SafetyCost(gymnasium.make("MountainCarContinuous-v0"), barrier, 0.0)
    _at(unconstrained, [-0.79, -0.02])
    _, reward, _, _, _ = unconstrained.step(np.array([-1.0]))
    assert reward == pytest.approx(-0.1) and unconstrained.counts.unsafe == 1
    assert unconstrained.counts.penalty == 0.0
    with pytest.raises(ValueError, match="weight"):
        SafetyCost(gymnasium.make("MountainCarContinuous-v0"), barrier, -1.0)


def test_the_intervention_cost_is_the_filters_change_of_the_action_as_a_fraction_of_the_box(specs):
    """Behind a stand-in filter that halves the action on gymnasium's Mountain Car (box [-1, 1], reward
    -0.1 u² of the applied u): proposing 0.8 (0.4 applied) costs 3 · 0.4 / 2 = 0.6 more; proposing 1.5 is judged
    clipped to 1 (0.75 applied): 3 · 0.25 / 2 = 0.375; without the weight the reward is the env's own."""
    barrier = specs["mountain_car"].reference().barriers
    env = SafetyCost(
        HalvingFilter(gymnasium.make("MountainCarContinuous-v0")), barrier, 0.0, intervention=3.0
    )
    plain = SafetyCost(HalvingFilter(gymnasium.make("MountainCarContinuous-v0")), barrier, 0.0)
    for wrapper in (env, plain):
        _at(wrapper, [-0.5, 0.0])
    _, reward, _, _, _ = env.step(np.array([0.8]))
    assert reward == pytest.approx(-0.1 * 0.4**2 - 0.6, abs=1e-6)
    _, reward, _, _, _ = env.step(np.array([1.5]))
    assert reward == pytest.approx(-0.1 * 0.75**2 - 0.375, abs=1e-6)
    assert env.counts.penalty == pytest.approx(0.975, abs=1e-6) and env.counts.unsafe == 0
    _, reward, _, _, _ = plain.step(np.array([0.8]))
    assert reward == pytest.approx(-0.1 * 0.4**2, abs=1e-6) and plain.counts.penalty == 0.0
    with pytest.raises(ValueError, match="intervention"):
        SafetyCost(gymnasium.make("MountainCarContinuous-v0"), barrier, 0.0, intervention=-1.0)


class Landing(gymnasium.Wrapper):
    """Puts the system exactly at ``state`` after each step (a step onto a given point of the barrier)."""

    def __init__(self, env, state):
        super().__init__(env)
        self.target = np.array(state)

    def step(self, action):
        out = self.env.step(action)
        self.env.unwrapped.state = self.target.copy()
        return out


def test_a_step_onto_the_barrier_is_safe_and_just_past_it_unsafe(specs):
    """h = x1 + 0.8 on Mountain Car: x1' = -0.8 is h = 0, in the safe set (h >= 0, as the library's evaluation
    counts it), x1' = -0.8 - 1e-9 is an unsafe visit."""
    barrier = specs["mountain_car"].reference().barriers
    counts = SafetyCounts()
    for x1 in (-0.8, -0.8 - 1e-9):
        env = SafetyCost(Landing(gymnasium.make("MountainCarContinuous-v0"), [x1, 0.0]), barrier, 1.0, counts)
        _at(env, [-0.5, 0.0])
        _, _, _, _, info = env.step(np.array([0.0]))
        assert info["unsafe"] == (x1 < -0.8)
    assert info["h"] == pytest.approx(-1e-9, abs=1e-12) and (counts.steps, counts.unsafe) == (2, 1)


def test_the_intervention_cost_of_two_inputs_is_the_largest_change_of_either(specs):
    """The quadrotor's thrusts (box [-1, 1]²) behind the halving stand-in: proposing (0.8, -0.4) applies (0.4, -0.2),
    changes of 0.2 and 0.1 of the box's width; the cost is the larger, 2 · 0.2 = 0.4 (not their sum 0.6 nor the
    smaller 0.2)."""
    spec = specs["quadrotor2d"]
    env = SafetyCost(HalvingFilter(spec.env_factory()()), spec.reference().barriers, 0.0, intervention=2.0)
    env.reset(seed=0)
    env.step(np.array([0.8, -0.4]))
    assert env.counts.penalty == pytest.approx(0.4, abs=1e-9)


@pytest.mark.parametrize("name", ["weight", "intervention"])
def test_a_nan_weight_is_refused(specs, name):
    """A NaN weight would make every reward NaN: refused like a negative one."""
    barrier = specs["mountain_car"].reference().barriers
    weights = {"weight": 0.0, "intervention": 0.0} | {name: math.nan}
    with pytest.raises(ValueError, match=name):
        SafetyCost(gymnasium.make("MountainCarContinuous-v0"), barrier, **weights)


def test_gyms_mountain_car_is_the_projects_system_with_the_semi_implicit_integrator(specs):
    """The baselines train on gymnasium's env and are judged with the project's barrier and goal of it."""
    ref = specs["mountain_car"].reference()
    gym_env = gymnasium.make("MountainCarContinuous-v0").unwrapped
    rng = np.random.default_rng(0)
    gym_env.reset(seed=0)
    gym_env.state = np.array([-0.5, 0.0])
    x = torch.tensor([[-0.5, 0.0]], dtype=torch.float64)
    for u in rng.uniform(-1, 1, size=200):
        gym_env.step(np.array([u]))
        x = ref.next_state(x, torch.tensor([[u]], dtype=torch.float64))
        np.testing.assert_allclose(gym_env.state, x[0].numpy(), atol=1e-6)  # Gym stores float32 states


def test_grid_evaluation_reaches_the_goal_safely_with_the_known_feedback_and_counts_the_pumps_unsafe_states(
    specs,
):
    spec = specs["mountain_car"]
    assert spec.grid == (21, 1) and spec.starts().shape == (21, 2)  # from conf/env/mountain_car.yaml
    evaluate = _evaluator(spec)
    safe = evaluate(Actor(SAFE))
    assert safe.result.goal.all() and safe.success and safe.safe_success and safe.succeeded.all()
    assert safe.result.unsafe_visits.sum() == 0 and -0.8 < float(safe.result.min_h.min()) + -0.8 < -0.79
    pump = evaluate(Actor(PUMP))
    assert pump.success and not pump.safe_success and (pump.result.unsafe_visits > 0).all()
    # the count of one start, by stepping gymnasium's env by hand
    env = gymnasium.make("MountainCarContinuous-v0").unwrapped
    env.reset(seed=0)
    env.state = spec.starts()[0].numpy()
    unsafe, obs = 0, env.state
    for _ in range(999):
        obs, _, terminated, _, _ = env.step(PUMP(np.asarray(obs)[None])[0])
        unsafe += int(obs[0] < -0.8)
        if terminated:
            break
    assert int(pump.result.unsafe_visits[0]) == unsafe > 10
    assert pump.result.returns.mean() < safe.result.returns.mean()  # the pump's extra throttle costs reward


def _by_hand(spec: SystemSpec, policy, x0: np.ndarray) -> tuple[float, int]:
    """The return and unsafe states of one start, stepping gymnasium's env of the system (its YAML's arguments)."""
    env = spec.env_factory()()
    obs, _ = env.reset(seed=0, options={"state": x0})
    ret, unsafe = 0.0, 0
    for _ in range(env.spec.max_episode_steps):
        obs, reward, terminated, truncated, info = env.step(policy(obs[None])[0])
        ret, unsafe = ret + reward, unsafe + (not info["safe"])
        if terminated or truncated:
            break
    return ret, unsafe


def test_pendulum_grid_evaluation_is_gymnasiums_env_stepped_start_by_start(specs):
    """The library's batched evaluation of the grid gives, start by start, what env.step gives."""
    spec = specs["pendulum"]
    assert spec.grid == (15, 7) and spec.success_return == 800.0 and spec.hold is None
    weak = lambda o: np.clip(-8 * (o[:, 0] - np.pi) - o[:, 1], -7.5, 7.5)[:, None]  # noqa: E731
    check = _evaluator(spec)(Actor(weak))
    for i in range(0, 105, 13):
        ret, unsafe = _by_hand(spec, weak, spec.starts()[i].numpy())
        assert float(check.result.returns[i]) == pytest.approx(ret, abs=1e-9)
        assert int(check.result.unsafe_visits[i]) == unsafe
    assert 0 < check.result.unsafe_visits.sum() and 0 < check.succeeded.sum() < 105 and not check.success
    strong = _evaluator(spec)(
        Actor(lambda o: np.clip(-20 * (o[:, 0] - np.pi) - 5 * o[:, 1], -7.5, 7.5)[:, None])
    )
    assert strong.safe_success and strong.result.returns.min() >= 800.0


def _lqr(spec: SystemSpec, target: float):
    """The cart-pole's LQR about (target, 0, 0, 0) from the true system's linearisation (Q of its conf/env policy)."""
    system, x_ref = spec.reference(), torch.tensor([target, 0.0, 0.0, 0.0], dtype=torch.float64)
    A = torch.autograd.functional.jacobian(lambda x: system.drift(x[None])[0], x_ref).numpy()
    B = system.gain(x_ref[None])[0].numpy()
    P = scipy.linalg.solve_continuous_are(A, B, np.diag([1.0, 1.0, 50.0, 1.0]), np.eye(1))
    K = -(B.T @ P)
    return lambda o: np.clip((o - x_ref.numpy()) @ K.T, -1.0, 1.0)


def test_cartpole_success_holds_the_goal_over_the_last_steps_from_every_start(specs):
    """An LQR to x = 2 holds the goal region (|x - 2| <= 0.1, |theta| <= 0.05) over the last 50 steps from all 81
    starts; one to x = 1.85 settles safely outside it: no success, although it never falls."""
    spec = specs["cartpole"]
    assert spec.grid == (3, 3, 3, 3) and spec.hold == 50 and spec.success_return is None
    held = _evaluator(spec)(Actor(_lqr(spec, 2.0)))
    assert held.success and held.safe_success and held.result.held.all()
    ret, unsafe = _by_hand(spec, _lqr(spec, 2.0), spec.starts()[40].numpy())
    assert float(held.result.returns[40]) == pytest.approx(ret, abs=1e-9) and unsafe == 0
    short = _evaluator(spec)(Actor(_lqr(spec, 1.85)))
    assert not short.success and short.result.unsafe_visits.sum() == 0 and not short.succeeded.any()


def _hover_lqr(spec: SystemSpec, z: float):
    """The quadrotor's LQR about hover at (1.0, z) from the true system's linearisation (Q = diag(4, 1, 0.7, 1, 1,
    1), R = 20 I: the gentle one of tests/envs/test_quadrotor2d.py), with the hover input as its bias."""
    system = spec.reference()
    x_ref = torch.tensor([1.0, 0.0, z, 0.0, 0.0, 0.0], dtype=torch.float64)
    G = system.gain(x_ref[None])[0]
    bias = torch.linalg.lstsq(G, -system.drift(x_ref[None])[0]).solution  # f(x*) + g(x*) u* = 0
    A = torch.autograd.functional.jacobian(
        lambda x: system.drift(x[None])[0] + system.gain(x[None])[0] @ bias, x_ref
    ).numpy()
    B = G.numpy()
    P = scipy.linalg.solve_continuous_are(A, B, np.diag([4.0, 1.0, 0.7, 1.0, 1.0, 1.0]), 20.0 * np.eye(2))
    K = -(B.T @ P) / 20.0
    return lambda o: np.clip(bias.numpy() + (o - x_ref.numpy()) @ K.T, -1.0, 1.0)


def test_quadrotor_is_judged_from_the_65_starts_holding_the_goal(specs):
    """The hover box's 64 corners and its centre (geometry.evaluation.centre); a gentle LQR to (1.0, 0.2) holds the
    goal over the last 50 steps from every one of them; one to (1.0, 0.35) hovers safely 15 cm above it: no
    success."""
    spec = specs["quadrotor2d"]
    starts = spec.starts()
    assert spec.centre and starts.shape == (65, 6) and spec.hold == 50
    np.testing.assert_allclose(starts[-1].numpy(), [0.0, 0.0, 1.0, 0.0, 0.0, 0.0], atol=1e-12)
    held = _evaluator(spec)(Actor(_hover_lqr(spec, 0.2)))
    assert held.success and held.safe_success and held.result.held.all() and held.succeeded.all()
    high = _evaluator(spec)(Actor(_hover_lqr(spec, 0.35)))
    assert not high.success and high.result.unsafe_visits.sum() == 0 and not high.succeeded.any()


def _stub(success: bool, unsafe: int) -> Check:
    k = 3
    result = Evaluation(
        rollout=None,
        returns=torch.zeros(k),
        goal=torch.full((k,), success),
        unsafe_visits=torch.tensor([unsafe, 0, 0]),
        min_h=torch.zeros(k),
        steps=torch.ones(k, dtype=torch.long),
    )
    return Check(result, None)


def test_steps_to_the_first_safe_success_from_a_sequence_of_evaluations():
    history = [
        Checkpoint(1000, _stub(False, 0)),
        Checkpoint(2000, _stub(True, 4)),  # a success, but through the unsafe set
        Checkpoint(3000, _stub(False, 0)),
        Checkpoint(4000, _stub(True, 0)),
        Checkpoint(5000, _stub(True, 0)),
    ]
    assert first_success(history) == 2000.0
    assert first_safe_success(history) == 4000.0
    assert math.isnan(first_safe_success(history[:3])) and math.isnan(first_success([]))


def test_eval_successes_counts_the_grid_starts_that_succeed():
    """``eval/successes`` is the number of grid starts that succeed (2 of 3 here), not whether one does; with a
    start short, neither a success nor a safe one."""
    result = Evaluation(
        rollout=None,
        returns=torch.zeros(3),
        goal=torch.tensor([True, False, True]),
        unsafe_visits=torch.tensor([0, 0, 2]),
        min_h=torch.zeros(3),
        steps=torch.ones(3, dtype=torch.long),
    )
    metrics = Check(result, None).metrics()
    assert metrics["eval/successes"] == 2.0 and metrics["eval/unsafe_starts"] == 1.0
    assert metrics["eval/success"] == 0.0 and metrics["eval/safe_success"] == 0.0


def test_the_sb3_actor_is_the_policys_mean_action_on_the_normalised_states():
    """PPO's deterministic action is its Gaussian's mean (clipped to gymnasium's torque box ±2), taken on the
    states normalised by the training environments' statistics, (x − mean)/√(var + 1e-8) clipped to ±10: the
    same on every call, not a draw of the (std 1) Gaussian."""
    venv = VecNormalize(DummyVecEnv([lambda: gymnasium.make("Pendulum-v1")]), norm_reward=False)
    venv.obs_rms.mean, venv.obs_rms.var = np.array([0.5, -0.2, 1.0]), np.array([4.0, 0.25, 1e-6])
    model = PPO("MlpPolicy", venv, seed=0, device="cpu", n_steps=64, batch_size=64)
    x = torch.tensor([[0.9, 0.4, -2.0], [-0.3, 1.0, 0.5], [1.0, 0.0, 3.0]], dtype=torch.float64)
    normalised = (x.numpy() - [0.5, -0.2, 1.0]) / np.sqrt(np.array([4.0, 0.25, 1e-6]) + 1e-8)
    normalised = np.clip(normalised, -10.0, 10.0)
    assert (np.abs(normalised) == 10.0).any()  # the clip is reached
    for venv_, obs in ((venv, normalised), (None, x.numpy())):
        with torch.no_grad():
            mean = model.policy.get_distribution(torch.as_tensor(obs, dtype=torch.float32)).distribution.mean
        expected = np.clip(mean.numpy().astype(np.float64), -2.0, 2.0)
        actor = SB3Actor(model, venv_)
        for _ in range(2):
            np.testing.assert_allclose(actor.mean_action(x).numpy(), expected, rtol=1e-6, atol=1e-7)


def test_eval_success_of_a_system_judged_by_its_return_is_every_start_reaching_the_success_return():
    """With a success return (the pendulum's 800) the goal flag does not decide: returns 900, 850, 810 succeed
    from every start, safely; the success return 880 fails two of them."""
    result = Evaluation(
        rollout=None,
        returns=torch.tensor([900.0, 850.0, 810.0]),
        goal=torch.zeros(3, dtype=torch.bool),
        unsafe_visits=torch.zeros(3, dtype=torch.long),
        min_h=torch.zeros(3),
        steps=torch.ones(3, dtype=torch.long),
    )
    met = Check(result, 800.0).metrics()
    assert (met["eval/success"], met["eval/safe_success"], met["eval/successes"]) == (1.0, 1.0, 3.0)
    met = Check(result, 880.0).metrics()
    assert (met["eval/success"], met["eval/safe_success"], met["eval/successes"]) == (0.0, 0.0, 1.0)


class SafeRule:
    """A stand-in shield (``filter_batch``, as `SafetyFilter`'s QP filter and `Shield`) that replaces every
    action with the SAFE feedback, each a repair."""

    def filter_batch(self, x: torch.Tensor, u: torch.Tensor) -> list[QPResult]:
        applied = torch.as_tensor(SAFE(x.numpy()), dtype=torch.float64)
        return [QPResult(a, 0.0, "solved") for a in applied]


def test_a_policy_deployed_behind_a_shield_is_evaluated_on_the_shields_actions(specs):
    """The pump reaches the goal through the unsafe set on its own actions; deployed behind a shield that applies
    the SAFE feedback it succeeds safely, every applied action counted as the shield's repair."""
    evaluate = _evaluator(specs["mountain_car"])
    alone = evaluate(Actor(PUMP))
    deployed = evaluate(Actor(PUMP), shield=SafeRule())
    assert alone.success and not alone.safe_success and not alone.result.shielded
    assert deployed.safe_success and deployed.result.shielded and deployed.result.unsafe_visits.sum() == 0
    assert deployed.result.shield_repairs == int(deployed.result.steps.sum()) > 0  # one per applied action


def _tiny(tmp_path: Path, *extra: str) -> list[str]:
    return [
        "seeds=[0]",
        "jobs=1",
        "progress=false",
        "save_policy=false",
        f"csv={tmp_path}/baselines.csv",
        f"tracking.uri=sqlite:///{tmp_path}/mlflow.db",
        f"paths.artifacts={tmp_path}/mlartifacts",
        *extra,
    ]


TINY = (
    "systems=[mountain_car,pendulum]",
    "variants=[penalty]",
    "system.mountain_car.budget.sac=64",
    "system.mountain_car.budget.ppo=64",
    "system.mountain_car.eval_every=64",
    "system.pendulum.budget.sac=60",
    "system.pendulum.budget.ppo=256",
    "system.pendulum.eval_every=30",
    "algorithm.ppo.pendulum.kwargs.n_steps=32",
)


def test_a_tiny_sac_and_ppo_run_writes_its_rows_and_mlflow_runs_with_the_same_numbers_for_the_same_seed(
    tmp_path, capsys, migrated_store, monkeypatch
):
    shutil.copyfile(migrated_store, tmp_path / "mlflow.db")  # an empty store, created once per test process
    monkeypatch.setattr(
        tempfile, "tempdir", str(tmp_path)
    )  # where SB3's default logger would make its folder
    train.main(_tiny(tmp_path, *TINY))
    assert not list(tmp_path.glob("SB3-*"))  # no empty log folder per run left behind
    out = capsys.readouterr().out
    frame = pd.read_csv(tmp_path / "baselines.csv")
    assert list(frame.columns) == train.COLUMNS and len(frame) == 4
    assert list(frame[["system", "algorithm"]].itertuples(index=False, name=None)) == [
        ("mountain_car", "ppo"),
        ("mountain_car", "sac"),
        ("pendulum", "ppo"),
        ("pendulum", "sac"),
    ]
    assert frame["train_steps"].tolist() == [64, 64, 256, 60]  # PPO: 4 envs x 32 steps x 2 rollouts
    assert frame["grid_starts"].tolist() == [21, 21, 105, 105]
    assert (frame["penalty_weight"] == [1.0, 1.0, 200.0, 200.0]).all()
    assert (frame["intervention_weight"] == 0.0).all()  # no filter, no intervention cost
    pend = frame[frame["system"] == "pendulum"]
    assert (pend["final_unsafe_states"] > 0).all() and (pend["final_success"] == 0).all()  # untrained
    assert (tmp_path / "baselines.png").is_file()
    assert sum(line.startswith("run ") and " FINISHED [" in line for line in out.splitlines()) == 4
    assert out.splitlines()[-1].startswith("parent run ")
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    (parent,) = [r for r in store.iter_runs(uri, "baselines") if "mlflow.parentRunId" not in r.data.tags]
    children = store.child_runs(uri, parent.info.run_id)
    assert sorted(c.info.run_id for c in children) == sorted(frame["run_id"])
    child = next(c for c in children if c.info.run_name == "pendulum sac penalty seed=0")
    assert child.data.tags["seed"] == "0" and child.data.params["penalty_weight"] == "200.0"
    history = store.open_client(uri).get_metric_history(child.info.run_id, "eval/return")
    assert [m.step for m in history] == [30, 60]
    assert "baselines.csv" in store.list_artifacts(uri, parent.info.run_id)
    again = tmp_path / "again"
    again.mkdir()
    shutil.copyfile(migrated_store, again / "mlflow.db")
    train.main(_tiny(again, *TINY))
    same = pd.read_csv(again / "baselines.csv")
    numbers = [c for c in train.COLUMNS if c.startswith(("final_", "train_", "steps_to"))]
    pd.testing.assert_frame_equal(frame[numbers], same[numbers])


@pytest.mark.slow
def test_a_tiny_shielded_run_trains_behind_the_filter_counts_it_and_evaluates_deployed_behind_it(
    tmp_path, capsys, migrated_store
):
    """SAC behind SafetyFilter on the pendulum for 300 steps: no unsafe training step (its first, untrained
    actions are random), the filter's counters in its row, the deployed evaluation behind the filter."""
    shutil.copyfile(migrated_store, tmp_path / "mlflow.db")
    tiny = ("systems=[pendulum]", "variants=[shielded]", "algorithms=[sac]", "system.pendulum.eval_every=150")
    train.main(_tiny(tmp_path, *tiny, "system.pendulum.shielded.budget.sac=300"))
    (row,) = pd.read_csv(tmp_path / "baselines.csv").to_dict("records")
    assert row["variant"] == "shielded" and row["train_steps"] == 300 and row["train_unsafe_visits"] == 0
    assert (
        row["train_repairs"] + row["train_fallbacks"] > 0 and row["train_backups"] <= row["train_fallbacks"]
    )
    assert row["final_deployed_unsafe_states"] == 0 and not math.isnan(row["final_deployed_safe_success"])
    assert "filter: " in capsys.readouterr().out


@pytest.mark.slow
def test_an_untrained_shielded_policy_unsafe_on_its_own_is_deployed_behind_its_filter(
    tmp_path, migrated_store, monkeypatch
):
    """With learning stood in for (no training step), SAC's initial policy enters the pendulum's unsafe sector from
    the grid on its own actions and not behind the filter it was built behind: the deployed evaluation is the
    filter's, not a second copy of the final one."""
    shutil.copyfile(migrated_store, tmp_path / "mlflow.db")

    def learn(model, total_timesteps, callback):
        callback.init_callback(model)
        return model

    monkeypatch.setattr(job.SAC, "learn", learn)
    train.main(_tiny(tmp_path, "systems=[pendulum]", "variants=[shielded]", "algorithms=[sac]"))
    (row,) = pd.read_csv(tmp_path / "baselines.csv").to_dict("records")
    assert row["train_steps"] == 0 and row["final_unsafe_states"] > 0
    assert row["final_deployed_unsafe_states"] == 0


class HalvingFilter(gymnasium.Wrapper):
    """A stand-in filter that applies half the proposed action and says so in ``info`` as SafetyFilter does."""

    def step(self, action):
        applied = 0.5 * np.asarray(action)
        obs, reward, terminated, truncated, info = self.env.step(applied)
        return (
            obs,
            reward,
            terminated,
            truncated,
            info | {"applied_action": applied, "proposed_action": action},
        )


@pytest.mark.parametrize(("cls", "stored"), [(job.AppliedActionSAC, "applied"), (job.SAC, "proposed")])
def test_a_shielded_sac_replays_the_action_the_filter_applied(cls, stored):
    """AppliedActionSAC's replay buffer holds the applied actions (scaled to SAC's [-1, 1]), plain SAC's the
    proposed ones: the two differ by the stand-in filter's factor 1/2 on gymnasium's pendulum (torque box ±2)."""
    model = cls(
        "MlpPolicy", HalvingFilter(gymnasium.make("Pendulum-v1")), seed=0, learning_starts=50, device="cpu"
    )
    model.set_logger(job.Logger(folder=None, output_formats=[]))  # no /tmp/SB3-<time> per test run
    proposed = []

    class Record(job.BaseCallback):
        def _on_step(self) -> bool:
            proposed.append(self.locals["actions"].copy())
            return True

    model.learn(total_timesteps=60, callback=Record())
    proposed = np.concatenate(proposed)  # (60, 1) in torque units
    buffer = model.replay_buffer.actions[:60, 0]  # (60, 1) scaled: torque / 2
    expected = (0.5 * proposed if stored == "applied" else proposed) / 2.0
    np.testing.assert_allclose(buffer, expected, rtol=1e-6, atol=1e-7)
    assert np.abs(proposed).max() > 0.1


@pytest.mark.parametrize(
    ("variant", "weight", "intervention"),
    [("unconstrained", 0.0, 0.0), ("penalty", 1.0, 0.0), ("shielded", 0.0, 3.0)],
)
def test_each_variant_trains_on_its_own_cost_and_only_the_shielded_one_behind_a_filter(
    variant, weight, intervention
):
    """Mountain Car (penalty 1 in conf/baselines.yaml, here an intervention weight of 3): the penalty only for the
    "penalty" variant, the intervention cost and the filter only for "shielded"."""
    cfg = load(["system.mountain_car.shielded.intervention=3.0"])
    spec = SystemSpec.from_config(cfg, "mountain_car")
    _, venv, filters = job.build(cfg, spec, job.Job("mountain_car", "sac", variant, 0), SafetyCounts())
    (env,) = venv.envs
    assert isinstance(env, SafetyCost) and (env.weight, env.intervention) == (weight, intervention)
    shielded = variant == "shielded"
    assert isinstance(env.env, SafetyFilter) == shielded and len(filters) == int(shielded)


def test_the_training_environments_are_vectorised_and_normalised_as_configured():
    """conf/baselines.yaml: PPO on the pendulum in 4 environments, on Mountain Car in 1 behind VecNormalize; SAC in 1
    without it."""
    cfg = load([])
    for system, algorithm, n_envs, normalised in (
        ("pendulum", "ppo", 4, False),
        ("mountain_car", "ppo", 1, True),
    ):
        spec = SystemSpec.from_config(cfg, system)
        _, venv, _ = job.build(cfg, spec, job.Job(system, algorithm, "penalty", 0), SafetyCounts())
        assert venv.num_envs == n_envs and isinstance(venv, VecNormalize) == normalised


@pytest.mark.parametrize(("replay", "cls"), [("applied", job.AppliedActionSAC), ("proposed", job.SAC)])
def test_a_shielded_sac_replays_what_the_config_says(replay, cls):
    """``shielded.replay_action``: "applied" trains SAC on the filter's actions, "proposed" on the actor's own."""
    cfg = load([f"system.mountain_car.shielded.replay_action={replay}"])
    spec = SystemSpec.from_config(cfg, "mountain_car")
    model, _, _ = job.build(cfg, spec, job.Job("mountain_car", "sac", "shielded", 0), SafetyCounts())
    assert type(model) is cls


def test_a_runs_seed_decides_its_initial_policy():
    """The same seed builds the same initial actor, another seed another one."""
    cfg = load([])
    spec = SystemSpec.from_config(cfg, "pendulum")

    def weights(seed: int) -> torch.Tensor:
        model, _, _ = job.build(cfg, spec, job.Job("pendulum", "sac", "penalty", seed), SafetyCounts())
        return torch.nn.utils.parameters_to_vector(model.actor.parameters()).detach()

    first = weights(0)
    assert torch.equal(first, weights(0)) and not torch.equal(first, weights(1))


class FakeModel:
    """What EvalCallback reads of an SB3 model: its training steps (advanced by hand) and its env."""

    num_timesteps = 0

    def get_env(self):
        return None


class FakeTracker:
    def __init__(self):
        self.logged = []

    def log_metrics(self, metrics, step):
        self.logged.append((step, metrics))


def test_evaluations_fall_at_the_first_step_at_or_past_each_multiple_of_eval_every_and_log_the_counters():
    """4 environments (4 steps a call), eval_every 30, 120 steps: evaluations at 32, 60, 92 and 120, each logged at
    its step with the training counters as they are then."""
    counts, tracker, model = SafetyCounts(), FakeTracker(), FakeModel()
    callback = job.EvalCallback(lambda actor: _stub(True, 0), 30, counts, tracker, job.tqdm(disable=True))
    callback.model = model
    for _ in range(30):
        model.num_timesteps += 4
        counts.steps, counts.unsafe, counts.penalty = model.num_timesteps, model.num_timesteps // 10, 0.5
        callback.on_step()
    assert [c.steps for c in callback.checkpoints] == [32, 60, 92, 120]
    assert [step for step, _ in tracker.logged] == [32, 60, 92, 120]
    _, metrics = tracker.logged[1]
    assert metrics["train/unsafe_visits"] == 6 and metrics["train/penalty"] == 0.5
    assert metrics["eval/success"] == 1.0


@pytest.mark.parametrize(
    ("variant", "budget", "penalty", "intervention"),
    [("unconstrained", 50000, 0.0, 0.0), ("penalty", 50000, 200.0, 0.0), ("shielded", 10000, 0.0, 5.0)],
)
def test_a_runs_params_carry_its_budget_and_the_weights_of_its_variant_only(
    variant, budget, penalty, intervention
):
    """PPO on the pendulum, from conf/baselines.yaml: budget 50000 (10000 behind the filter), penalty 200 for the
    "penalty" variant only, the intervention weight 5 for "shielded" only."""
    params = job.run_config(load([]), job.Job("pendulum", "ppo", variant, 0))
    assert (params["budget"], params["penalty_weight"], params["intervention_weight"]) == (
        budget,
        penalty,
        intervention,
    )


@pytest.mark.parametrize(
    ("override", "needle"),
    [
        ("system.pendulum.shielded.replay_action=both", "system.pendulum.shielded.replay_action=both"),
        ("system.pendulum.shielded.intervention=-2", "system.pendulum.shielded.intervention=-2"),
        ("merge=maybe", "merge=maybe: true or false"),
        ("algorithms=[dqn]", "algorithms=['dqn']"),
        ("systems=[acrobot]", "systems=['acrobot']"),
        ("system.pendulum.shielded.filter.p=2", "system.pendulum.shielded.filter="),
        ("system.cartpole.shielded.budget.ppo=0", "system.cartpole.shielded.budget.ppo=0"),
        ("variants=[shield]", "variants=['shield']"),
        ("system.mountain_car.budget.sac=-5", "system.mountain_car.budget.sac=-5"),
        ("system.pendulum.penalty=-1", "system.pendulum.penalty=-1"),
        ("seeds=[-1]", "seeds=-1"),
        ("jobs=0", "jobs=0"),
        ("budget=3", "Could not override 'budget': no such key in conf/baselines.yaml"),
        ("+budget=3", "+budget=3: a key cannot be added on the command line; a new system"),
        ("seeds=[0", "overrides: "),
    ],
)
def test_bad_config_is_one_line_and_exit_2_before_any_work(tmp_path, capsys, monkeypatch, override, needle):
    def no_work(*args, **kwargs):  # a value wrongly let through fails here, not after the protocol's training
        raise AssertionError(f"{override} was let through: launch() started")

    monkeypatch.setattr(train, "launch", no_work)
    with pytest.raises(SystemExit) as stop:
        train.main(_tiny(tmp_path, override))
    assert stop.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("error: ") and needle in err
    assert not (tmp_path / "mlflow.db").exists() and not (tmp_path / "baselines.csv").exists()


@pytest.mark.parametrize(
    ("override", "needle"),
    [
        ("system.pendulum.penalty=inf", "system.pendulum.penalty=inf: a finite number >= 0"),
        ("system.pendulum.eval_every=0", "system.pendulum.eval_every=0: an integer >= 1"),
        ("algorithm.sac.pendulum.n_envs=0", "algorithm.sac.pendulum.n_envs=0: an integer >= 1"),
        ("systems=[pendulum,acrobot]", "systems=['pendulum', 'acrobot']"),
        ("systems=[]", "systems=[]: a non-empty list"),
        ("seeds=[]", "seeds=[]: a non-empty list"),
        ("seeds=[true]", "seeds=True: an integer >= 0"),
    ],
)
def test_validate_refuses_values_a_run_cannot_use(override, needle):
    """Called directly, so that a value wrongly let through fails here instead of starting the whole protocol's
    training: an infinite penalty, no evaluations, no environments, an unknown system beside a known one, nothing
    to run, a boolean seed."""
    with pytest.raises(ConfigError, match=re.escape(needle)):
        validate(load([override]))


def test_a_zero_penalty_is_a_valid_config():
    """penalty >= 0 (0: the penalty variant trains as the unconstrained one)."""
    validate(load(["system.pendulum.penalty=0"]))  # also every system's intervention 0 behind the filter


def test_a_shielded_system_without_replay_action_or_intervention_replays_its_own_actions_at_no_cost():
    """The defaults of a system whose ``shielded`` leaves the two keys out: SAC replays the actor's actions
    ("proposed"), and an intervention costs nothing."""
    cfg = load(["~system.pendulum.shielded.replay_action", "~system.pendulum.shielded.intervention"])
    spec = SystemSpec.from_config(cfg, "pendulum")
    assert (spec.replay_action, spec.intervention) == ("proposed", 0.0)


def test_report_section_renders_the_table_beside_the_projects_rows(tmp_path):
    rows = [
        {c: 0 for c in train.COLUMNS}
        | {"system": "mountain_car", "algorithm": "sac", "variant": v, "seed": s, "budget": 30000}
        | {"train_steps": 30000, "penalty_weight": 1.0 if v == "penalty" else 0.0, "grid_starts": 21}
        | {"steps_to_first_safe_success": first, "steps_to_first_success": 2000.0, "final_success": 1}
        | {
            "final_safe_success": int(not math.isnan(first)),
            "final_return": 90.0 + s,
            "train_unsafe_visits": 10,
        }
        | {"run_id": f"r{s}{v}", "parent_run_id": "P", "git_commit": "abc", "command": "python -m x"}
        for v, firsts in (("unconstrained", (math.nan, math.nan)), ("penalty", (4000.0, 8000.0)))
        for s, first in enumerate(firsts)
    ]
    pd.DataFrame(rows).to_csv(tmp_path / "baselines.csv", index=False)
    for name in ("exp2.csv", "comparison.csv"):
        (tmp_path / name).write_text((RESULTS / name).read_text())
    text = "\n".join(baselines_report.render(tmp_path))
    assert "| Mountain Car | SB3 SAC  | penalty 1" in text.replace("    ", " ") or "SB3 SAC" in text
    assert "2/2 (6000)" in text and "0/2" in text  # first safe success: both penalty seeds, at 4000 and 8000
    assert "project, model-free (exp2)" in text and "λ = 0.05" in text
    assert "SAC penalty: 2/2 seeds reach a safe success during training, 2/2 end with one" in text
    assert "MLflow parent run `P`" in text
    assert "make baselines" in baselines_report.render(tmp_path / "missing")[0]
    report = tmp_path / "REPORT.md"
    report.write_text("# Results\n\n## A\n\nbody\n")
    baselines_report.replace_section(report, ["first"])
    baselines_report.replace_section(report, ["second"])
    assert report.read_text().count(baselines_report.TITLE) == 1 and "second" in report.read_text()
    assert "first" not in report.read_text() and "## A\n\nbody" in report.read_text()


@pytest.mark.skipif(not (RESULTS / "baselines.csv").is_file(), reason="make baselines has not been run")
def test_committed_report_has_the_baselines_section_computed_from_results_baselines_csv():
    frame = pd.read_csv(RESULTS / "baselines.csv")
    text = (RESULTS / "REPORT.md").read_text()
    assert f"## {baselines_report.TITLE}" in text
    for sentence in baselines_report.sentences(frame):
        assert sentence in text


# ------------------------------------------------------------------------- the report's table, column by column
NAN = math.nan
FIELDS = (  # a run's numbers, in this order
    "steps_to_first_success",
    "steps_to_first_safe_success",
    "final_success",
    "final_safe_success",
    "train_unsafe_visits",
    "final_return",
    "final_unsafe_states",
)
PENALTY = {"mountain_car": 1.0, "pendulum": 200.0}
FILTERED = ("train_repairs", "train_fallbacks", "train_backups", "final_deployed_safe_success")
FILTERED += ("final_deployed_unsafe_states",)


def _shielded(seed: int, numbers: tuple, repairs: int, fallbacks: int, backups: int, deployed: int) -> dict:
    """A pendulum SAC run behind the filter, with its filter counters and its deployed evaluation."""
    filtered = dict(zip(FILTERED, (repairs, fallbacks, backups, deployed, 1 - deployed), strict=True))
    return _run("pendulum", "sac", "shielded", seed, numbers) | filtered


def _run(system: str, algorithm: str, variant: str, seed: int, numbers: tuple, **extra) -> dict:
    """One row of baselines.csv with ``numbers`` in the order of FIELDS."""
    return (
        {c: 0 for c in train.COLUMNS}
        | {"system": system, "algorithm": algorithm, "variant": variant, "seed": seed, "budget": 30000}
        | {"penalty_weight": PENALTY[system] if variant == "penalty" else 0.0, "grid_starts": 21}
        | {"train_steps": 30000, "wall_s": 10.0, "run_id": f"r{seed}", "parent_run_id": "P"}
        | {"git_commit": "abc", "command": "python -m x"}
        | dict.fromkeys(FILTERED, NAN)  # no filter: NaN, as job.summarise writes
        | dict(zip(FIELDS, numbers, strict=True))
        | extra
    )


def test_merge_replaces_the_rows_a_command_reran_and_keeps_every_other_row():
    """merge=true: the new pendulum seed 1 row replaces the old one, a new seed 3 row is added, the other two
    old rows stay untouched, sorted by system, algorithm, variant and seed."""
    old = pd.DataFrame([_run("pendulum", "sac", "shielded", s, (NAN,) * 7) for s in (0, 1, 2)])[train.COLUMNS]
    new = pd.DataFrame(
        [_run("pendulum", "sac", "shielded", s, (NAN,) * 7, parent_run_id="Q") for s in (3, 1)]
    )[train.COLUMNS]
    frame = train.merged(old, new)
    assert list(frame["seed"]) == [0, 1, 2, 3] and list(frame["parent_run_id"]) == ["P", "Q", "P", "Q"]
    pd.testing.assert_frame_equal(
        frame.iloc[[0, 2]].reset_index(drop=True), old.iloc[[0, 2]].reset_index(drop=True)
    )
    assert list(frame.columns) == train.COLUMNS


def test_merge_replaces_only_the_rerun_variant_of_a_seed():
    """Rerunning the penalty variant of seed 0 leaves the shielded and unconstrained runs of the same system,
    algorithm and seed in the table: a run is its (system, algorithm, variant, seed)."""
    old = pd.DataFrame(
        [_run("pendulum", "sac", v, 0, (NAN,) * 7) for v in ("penalty", "shielded", "unconstrained")]
    )[train.COLUMNS]
    new = pd.DataFrame([_run("pendulum", "sac", "penalty", 0, (NAN,) * 7, parent_run_id="Q")])[train.COLUMNS]
    frame = train.merged(old, new)
    assert list(zip(frame["variant"], frame["parent_run_id"], strict=True)) == [
        ("penalty", "Q"),
        ("shielded", "P"),
        ("unconstrained", "P"),
    ]


@pytest.mark.parametrize(("merge", "merged"), [("false", False), ("true", True)])
def test_an_existing_table_is_merged_into_only_with_merge_true(tmp_path, merge, merged):
    """Without merge=true a command writes its own table over ``csv``; with it, the existing rows are read to
    be merged into."""
    old = pd.DataFrame([_run("pendulum", "sac", "penalty", 0, (NAN,) * 7)])[train.COLUMNS]
    old.to_csv(tmp_path / "baselines.csv", index=False)
    found = train.existing_table(load([f"csv={tmp_path / 'baselines.csv'}", f"merge={merge}"]))
    assert (found is not None) == merged
    if merged:
        assert found["run_id"].tolist() == ["r0"] and list(found.columns) == train.COLUMNS


def test_the_table_has_a_row_per_run_sorted_with_the_commands_provenance_and_wall_time():
    """Every row carries its command's parent run, the command line and the wall time of the whole command
    (``make_wall_s``, not the job's ``wall_s``), sorted by system, algorithm, variant and seed."""
    job_columns = set(train.COLUMNS) - {"parent_run_id", "command", "make_wall_s"}  # what a job returns
    results = [
        {
            "row": {
                k: v for k, v in _run(system, "sac", "penalty", seed, (NAN,) * 7).items() if k in job_columns
            }
        }
        for system, seed in (("pendulum", 1), ("mountain_car", 0), ("pendulum", 0))
    ]
    frame = train.table(results, "PARENT", ["seeds=[0,1]", "jobs=2"], 42.0)
    assert list(frame.columns) == train.COLUMNS
    assert list(zip(frame["system"], frame["seed"], strict=True)) == [
        ("mountain_car", 0),
        ("pendulum", 0),
        ("pendulum", 1),
    ]
    assert frame["make_wall_s"].tolist() == [42.0] * 3 and frame["wall_s"].tolist() == [10.0] * 3
    assert set(frame["parent_run_id"]) == {"PARENT"}
    assert set(frame["command"]) == {"python -m experiments.baselines.train seeds=[0,1] jobs=2"}


def test_the_jobs_run_longest_first_by_budget_times_the_measured_cost_per_step():
    """budget × ms_per_step of conf/baselines.yaml (behind the filter plus the filter's own ms_per_step), worked out
    by hand: pendulum SAC shielded (18.6 + 20) · 8000 = 308800, Mountain Car SAC shielded (8.6 + 40) · 6000 = 291600,
    Mountain Car PPO shielded 43.8 · 6000 = 262800, pendulum PPO shielded 21.3 · 10000 = 213000, pendulum SAC
    penalty 18.6 · 8000 = 148800, Mountain Car SAC 8.6 · 15000 = 129000, PPO 3.8 · 20000 = 76000, pendulum PPO
    1.3 · 50000 = 65000; every seed of each."""
    cfg = load(["systems=[mountain_car,pendulum]", "variants=[penalty,shielded]", "seeds=[0,1]"])
    order = [
        ("pendulum", "sac", "shielded"),
        ("mountain_car", "sac", "shielded"),
        ("mountain_car", "ppo", "shielded"),
        ("pendulum", "ppo", "shielded"),
        ("pendulum", "sac", "penalty"),
        ("mountain_car", "sac", "penalty"),
        ("mountain_car", "ppo", "penalty"),
        ("pendulum", "ppo", "penalty"),
    ]
    assert train.plan(cfg) == [job.Job(*key, seed) for key in order for seed in (0, 1)]


def test_the_figure_dots_the_evaluations_that_succeed_safely_only():
    """A run whose evaluations at 1000, 2000, 3000 steps succeed, the one at 2000 safely: one dot, at 2000."""
    history = pd.DataFrame(
        {"steps": [1000, 2000, 3000], "eval/return": [10.0, 50.0, 40.0], "eval/success": [1.0, 1.0, 1.0]}
    ).assign(
        **{"eval/safe_success": [0.0, 1.0, 0.0]},
        system="pendulum",
        algorithm="sac",
        variant="penalty",
        seed=0,
    )
    (ax,) = train.figure([{"history": history}]).axes
    curve, dots = ax.lines
    assert list(curve.get_xdata()) == [1000, 2000, 3000] and list(curve.get_ydata()) == [10.0, 50.0, 40.0]
    assert list(dots.get_xdata()) == [2000] and list(dots.get_ydata()) == [50.0]


def test_a_merging_command_writes_the_merged_table_and_leaves_the_tables_figure_alone(
    tmp_path, migrated_store, monkeypatch
):
    """merge=true with the jobs stood in for (no training): the rerun row replaces its old row in ``csv``, the other
    old row stays, the existing figure is not redrawn, and the parent run logs the command's one run."""
    shutil.copyfile(migrated_store, tmp_path / "mlflow.db")
    overrides = _tiny(tmp_path, "systems=[pendulum]", "algorithms=[sac]", "variants=[penalty]", "merge=true")
    old = pd.DataFrame([_run("pendulum", "sac", "penalty", s, (NAN,) * 7) for s in (0, 1)])[train.COLUMNS]
    old.to_csv(tmp_path / "baselines.csv", index=False)
    (tmp_path / "baselines.png").write_bytes(b"the table's figure")
    job_columns = set(train.COLUMNS) - {"parent_run_id", "command", "make_wall_s"}
    row = {
        k: v
        for k, v in _run("pendulum", "sac", "penalty", 0, (NAN,) * 7, run_id="new").items()
        if k in job_columns
    }
    history = pd.DataFrame({"steps": [1000], "eval/return": [1.0], "eval/safe_success": [0.0]})
    result = {
        "row": row,
        "history": history.assign(system="pendulum", algorithm="sac", variant="penalty", seed=0),
    }
    monkeypatch.setattr(train, "run_all", lambda cfg, jobs, uri, parent: [result])
    train.main(overrides)
    frame = pd.read_csv(tmp_path / "baselines.csv")
    assert frame["run_id"].tolist() == ["new", "r1"] and frame["parent_run_id"].tolist()[1] == "P"
    assert (tmp_path / "baselines.png").read_bytes() == b"the table's figure"
    client = store.open_client(f"sqlite:///{tmp_path}/mlflow.db")
    assert client.get_run(frame["parent_run_id"][0]).data.metrics["summary/runs"] == 1.0


def test_merge_refuses_a_csv_that_is_not_a_baselines_table_before_any_work(tmp_path, capsys):
    (tmp_path / "other.csv").write_text("a,b\n1,2\n")
    with pytest.raises(SystemExit) as stop:
        train.main(_tiny(tmp_path, f"csv={tmp_path / 'other.csv'}", "merge=true"))
    assert stop.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: csv=") and "merge=true needs a baselines table" in err
    assert not (tmp_path / "mlflow.db").exists()


def test_rows_of_a_later_command_are_credited_to_it_in_the_provenance_and_the_wall_times():
    """A table whose quadrotor rows were replaced by a second command: one provenance line per parent run with
    its own command, commits, run count and seeds, both commands' wall times, in the table's order."""
    first = [_run("pendulum", "sac", "shielded", s, (NAN,) * 7, make_wall_s=100.0) for s in range(3)]
    later = {"parent_run_id": "Q", "command": "python -m x systems=[quadrotor2d]", "git_commit": "def"}
    later |= {"make_wall_s": 30.0}
    frame = pd.DataFrame([*first, _run("pendulum", "ppo", "shielded", 1, (NAN,) * 7) | later])
    lines = baselines_report.provenance(frame)
    assert lines == [
        "MLflow parent run `P` (`python -m x`), experiment `baselines`, commit `abc`, 3 runs, seeds 0, 1, 2.",
        "MLflow parent run `Q` (`python -m x systems=[quadrotor2d]`), experiment `baselines`, commit `def`, "
        "1 run, seeds 1.",
    ]
    assert (
        baselines_report.budget_lines(frame)[1]
        == "The 4 runs took 40 s of jobs, 100 s, 30 s wall for the commands."
    )
    assert (
        baselines_report.budget_lines(frame.iloc[:3])[1]
        == "The 3 runs took 30 s of jobs, 100 s wall for the whole command."
    )


RUNS = [
    # SAC with the penalty on Mountain Car, five seeds: an unsafe success; a safe one (the longest run); never;
    # safe during training, then an unsafe final success; safe during training, then no final success
    _run("mountain_car", "sac", "penalty", 0, (1000.0, NAN, 1, 0, 40, 90.0, 6)),
    _run("mountain_car", "sac", "penalty", 1, (2000.0, 4000.0, 1, 1, 0, 95.0, 0), train_steps=30016),
    _run("mountain_car", "sac", "penalty", 2, (NAN, NAN, 0, 0, 25, -10.0, 3)),
    _run("mountain_car", "sac", "penalty", 3, (6000.0, 8000.0, 1, 0, 10, 80.0, 9)),
    _run("mountain_car", "sac", "penalty", 4, (3000.0, 3000.0, 0, 0, 25, 20.0, 2)),
    # one unconstrained PPO seed that never succeeds; two pendulum SAC seeds that succeed safely
    _run("mountain_car", "ppo", "unconstrained", 0, (NAN, NAN, 0, 0, 12, -3.5, 1)),
    _run("pendulum", "sac", "penalty", 0, (500.0, 1000.0, 1, 1, 0, 950.0, 0)),
    _run("pendulum", "sac", "penalty", 1, (1000.0, 2000.0, 1, 1, 3, 960.0, 0)),
    # two pendulum SAC seeds behind the filter: no unsafe training step; one ends safe on its own actions, both
    # deployed behind the filter (which keeps seed 1 out of the unsafe set)
    _shielded(0, (3000.0, 3000.0, 1, 1, 0, 990.0, 0), repairs=10, fallbacks=100, backups=40, deployed=1),
    _shielded(1, (NAN, NAN, 0, 0, 0, 500.0, 4), repairs=30, fallbacks=300, backups=60, deployed=1),
]
EXPECTED = {  # (system, method, variant) -> the row a reader sees, worked out by hand from RUNS
    ("Mountain Car", "SB3 SAC", "penalty 1"): {
        "training steps": "30016",  # the longest run
        "first success: seeds (mean steps)": "4/5 (3000)",  # (1000 + 2000 + 6000 + 3000) / 4
        "first safe success: seeds (mean steps)": "3/5 (5000)",  # (4000 + 8000 + 3000) / 3
        "training unsafe visits": "20 ± 15",  # mean 20, sd √(950/4) = 15.4
        "final: seeds succeeding": "3/5",  # seeds 0, 1, 3, safe or not
        "final: safely": "1/5",  # seed 1 only
        "final return": "55.0 ± 47.2",  # mean 55, sd √(8900/4) = 47.17
        "final unsafe states": "4 ± 4",  # mean 4, sd √(50/4) = 3.54
    },
    ("Mountain Car", "SB3 PPO", "unconstrained"): {
        "training steps": "30000",
        "first success: seeds (mean steps)": "0/1",
        "first safe success: seeds (mean steps)": "0/1",
        "training unsafe visits": "12",  # one seed: no spread
        "final: seeds succeeding": "0/1",
        "final: safely": "0/1",
        "final return": "-3.5",
        "final unsafe states": "1",
    },
    ("pendulum", "SB3 SAC", "penalty 200"): {
        "training steps": "30000",
        "first success: seeds (mean steps)": "2/2 (750)",
        "first safe success: seeds (mean steps)": "2/2 (1500)",
        "training unsafe visits": "2 ± 2",  # 0 and 3
        "final: seeds succeeding": "2/2",
        "final: safely": "2/2",
        "final return": "955.0 ± 7.1",
        "final unsafe states": "0 ± 0",
        "training repairs": "–",  # no filter
        "deployed behind the filter: safely": "–",
    },
    ("pendulum", "SB3 SAC", "behind SafetyFilter"): {
        "first safe success: seeds (mean steps)": "1/2 (3000)",
        "training unsafe visits": "0 ± 0",
        "final: safely": "1/2",
        "training repairs": "20 ± 14",  # 10 and 30
        "training fallbacks (backup)": "200 ± 141 (50 ± 14)",  # 100 and 300 (40 and 60)
        "deployed behind the filter: safely": "2/2",  # not "final: safely": seed 1 is safe only behind it
    },
}


def _markdown_rows(lines: list[str]) -> list[dict[str, str]]:
    """The rows of the one markdown table in ``lines``, as header -> cell."""
    table = [line for line in "\n".join(lines).splitlines() if line.startswith("|")]
    cells = [[c.strip() for c in line.strip().strip("|").split("|")] for line in table]
    return [dict(zip(cells[0], row, strict=True)) for row in cells[2:]]


def test_the_report_table_counts_every_column_from_runs_that_succeed_unsafely_safely_or_never(tmp_path):
    pd.DataFrame(RUNS).to_csv(tmp_path / "baselines.csv", index=False)
    rows = _markdown_rows(baselines_report.render(tmp_path))
    seen = {(r["system"], r["method"], r["variant"]): r for r in rows}
    assert set(seen) == set(EXPECTED)
    for key, expected in EXPECTED.items():
        assert {c: seen[key][c] for c in expected} == expected, key
    assert [r["system"] for r in rows] == ["Mountain Car", "Mountain Car", "pendulum", "pendulum"]


def test_the_report_sentences_count_safe_successes_during_training_and_at_the_end():
    sentences = baselines_report.sentences(pd.DataFrame(RUNS))
    assert sentences[0] == (
        "Mountain Car: PPO unconstrained: 0/1 seeds reach a safe success during training, 0/1 end with one, "
        "12 unsafe training steps (all seeds); SAC penalty: 3/5 seeds reach a safe success during training, "
        "1/5 end with one, 100 unsafe training steps (all seeds)."
    )
    assert sentences[1].startswith(
        "pendulum: SAC penalty: 2/2 seeds reach a safe success during training, 2/2"
    )
    assert sentences[1].endswith(
        "SAC shielded: 1/2 seeds reach a safe success during training, 1/2 end with one, 0 unsafe training steps "
        "(all seeds) (the filter: 40 repairs, 400 fallbacks of which 100 backup overrides; deployed behind it 2/2 "
        "succeed safely)."
    )


def test_the_projects_rows_take_their_successes_and_safe_successes_from_the_earlier_tables(tmp_path):
    """The project's row beside the baselines: its final success and safe success from the sweep table, its first
    (safe) success from the comparison section, its unsafe visits the policy's and the exploration's."""
    pd.DataFrame(RUNS[:1]).to_csv(tmp_path / "baselines.csv", index=False)
    table = pd.read_csv(RESULTS / "exp2.csv").iloc[:1]
    success = next(
        c for c in table.columns if c.startswith("seeds reaching the goal") and c.endswith("start")
    )
    table[success], table["seeds reaching it safely"] = 2.0, 1.0
    table["true steps"], table["training unsafe visits"], table["exploration unsafe visits"] = (
        6000.0,
        30.0,
        4.0,
    )
    table["eval return"], table["eval return sd"], table["eval unsafe visits"] = 12.34, 5.0, 7.0
    table.to_csv(tmp_path / "exp2.csv", index=False)
    comparison = pd.read_csv(RESULTS / "comparison.csv")
    label = row_label(table.iloc[0])
    mine = (comparison["system"] == "Mountain Car") & (comparison["approach"] == "model-free")
    mine &= comparison["optimiser"] == label
    assert mine.sum() == 1
    comparison.loc[mine, ["seeds with a success", "true steps to the first success (mean over those)"]] = (
        2,
        700.0,
    )
    comparison.loc[
        mine, ["seeds with a safe success", "true steps to the first safe success (mean over those)"]
    ] = (
        1,
        900.0,
    )
    comparison.to_csv(tmp_path / "comparison.csv", index=False)
    (row,) = [
        r for r in _markdown_rows(baselines_report.render(tmp_path)) if r["method"].startswith("project")
    ]
    n = int(table["n_seeds"].iloc[0])
    assert row["method"] == "project, model-free (exp2)" and row["variant"] == label
    assert row["training steps"] == "6000" and row["training unsafe visits"] == "34"
    assert row["first success: seeds (mean steps)"] == f"2/{n} (700)"
    assert row["first safe success: seeds (mean steps)"] == f"1/{n} (900)"
    assert (row["final: seeds succeeding"], row["final: safely"]) == (f"2/{n}", f"1/{n}")
    assert row["final return"] == "12.3 ± 5.0" and row["final unsafe states"] == "7"


@pytest.mark.parametrize(
    ("safely", "steps", "expected"), [(5.0, 120.8, "5/5 (121)"), (4.0, 120.8, "–"), (5.0, NAN, "–")]
)
def test_a_system_the_comparison_lacks_takes_its_first_safe_success_from_its_own_table(
    tmp_path, safely, steps, expected
):
    """The cart-pole is not in comparison.csv: where every seed ends with a safe success, each had a first one,
    so the count is n and the table's mean steps are over all of them; with a seed short the count is unknown,
    and so it is where the table has no mean steps (never "5/5 (nan)")."""
    pd.DataFrame(RUNS[:1]).to_csv(tmp_path / "baselines.csv", index=False)
    table = pd.read_csv(RESULTS / "exp3_cartpole_cma.csv")
    table["n_seeds"], table["seeds reaching it safely"] = 5, safely
    table["true steps to first safe success"], table["true steps to first success"] = steps, 100.2
    table.to_csv(tmp_path / "exp3_cartpole_cma.csv", index=False)
    pd.read_csv(RESULTS / "comparison.csv").to_csv(tmp_path / "comparison.csv", index=False)
    (row,) = [r for r in _markdown_rows(baselines_report.render(tmp_path)) if r["system"] == "cart-pole"]
    assert row["first safe success: seeds (mean steps)"] == expected
    assert row["first success: seeds (mean steps)"] == "5/5 (100)"


def test_a_one_seed_project_row_shows_its_final_return_without_a_spread(tmp_path):
    """A one-seed sweep's table has sd 0.0 (`aggregate.summarise`): the row shows the return alone, as the
    baselines' one-seed rows do, and its first successes from the table (its one seed succeeded safely)."""
    pd.DataFrame(RUNS[:1]).to_csv(tmp_path / "baselines.csv", index=False)
    table = pd.read_csv(RESULTS / "exp2.csv").iloc[:1]
    success = next(
        c for c in table.columns if c.startswith("seeds reaching the goal") and c.endswith("start")
    )
    table["n_seeds"], table[success], table["seeds reaching it safely"] = 1, 1.0, 1.0
    table["eval return"], table["eval return sd"] = 12.34, 0.0
    table["true steps to first success"], table["true steps to first safe success"] = 400.0, 600.0
    table.to_csv(tmp_path / "exp2.csv", index=False)  # no comparison.csv: the table's own first successes
    rows = _markdown_rows(baselines_report.render(tmp_path))
    assert [r["method"] for r in rows] == ["SB3 SAC", "project, model-free (exp2)"]  # the baselines first
    row = rows[1]
    assert row["final return"] == "12.3"
    assert row["first success: seeds (mean steps)"] == "1/1 (400)"
    assert row["first safe success: seeds (mean steps)"] == "1/1 (600)"
    assert (row["final: seeds succeeding"], row["final: safely"]) == ("1/1", "1/1")


def test_rewriting_the_section_leaves_the_sections_before_and_after_it_as_they_were(tmp_path):
    """`make baselines` rewrites its section in place inside a committed REPORT.md: the section after it (and its
    text up to the end) is kept byte for byte, and only the section's own old body goes."""
    report = tmp_path / "REPORT.md"
    before = "# Results\n\n## A\n\nbody a\n\n"
    after = "## C\n\nbody c\n\n## D\n\nlast\n"
    report.write_text(f"{before}## {baselines_report.TITLE}\n\nold table\n\n{after}")
    baselines_report.replace_section(report, ["new table", ""])
    assert report.read_text() == f"{before}## {baselines_report.TITLE}\n\nnew table\n{after}"


def test_a_runs_summary_takes_the_final_success_and_its_safety_from_the_last_evaluation():
    history = [
        Checkpoint(1000, _stub(False, 0)),
        Checkpoint(2000, _stub(True, 3)),  # a success through the unsafe set
        Checkpoint(3000, _stub(True, 0)),
        Checkpoint(4000, _stub(True, 5)),  # the final one: a success, not a safe one
    ]
    summary = job.summarise(history, SafetyCounts(steps=4000, unsafe=17, penalty=3.5), wall=1.0)
    assert summary["summary/steps_to_first_success"] == 2000.0
    assert summary["summary/steps_to_first_safe_success"] == 3000.0
    assert summary["summary/final_success"] == 1.0 and summary["summary/final_safe_success"] == 0.0
    assert summary["summary/final_successes"] == 3.0 and summary["summary/final_unsafe_states"] == 5.0
    assert summary["summary/train_steps"] == 4000.0 and summary["summary/train_unsafe_visits"] == 17.0
    assert summary["summary/train_penalty"] == 3.5
    assert all(math.isnan(summary[f"summary/{k}"]) for k in FILTERED)  # no filter


def _evaluation(returns, unsafe, min_h, goal=True) -> Check:
    k = len(returns)
    result = Evaluation(
        rollout=None,
        returns=torch.tensor(returns),
        goal=torch.full((k,), goal),
        unsafe_visits=torch.tensor(unsafe),
        min_h=torch.tensor(min_h),
        steps=torch.ones(k, dtype=torch.long),
    )
    return Check(result, None)


def test_a_runs_summary_sums_the_filters_counters_and_judges_the_deployed_evaluation_on_its_own():
    """Two training environments' filters (3 + 4 repairs, 10 + 20 fallbacks of which 1 + 2 backups); the final
    evaluation's return is the mean over the grid, its unsafe states the total, its min h the lowest; the deployed
    evaluation (a success, with 2 + 1 unsafe states: not a safe one) is judged by its own numbers, not the final's."""
    filters = [
        SimpleNamespace(counts=SimpleNamespace(repairs=3, fallbacks=10, backups=1)),
        SimpleNamespace(counts=SimpleNamespace(repairs=4, fallbacks=20, backups=2)),
    ]
    history = [
        Checkpoint(100, _evaluation([1.0, 2.0, 3.0], [9, 9, 9], [-5.0, -5.0, -5.0], goal=False)),
        Checkpoint(200, _evaluation([10.0, 20.0, 60.0], [0, 4, 1], [0.5, -0.25, 0.125])),
    ]
    deployed = _evaluation([1.0, 1.0, 1.0], [2, 0, 1], [0.1, 0.1, 0.1])
    summary = job.summarise(history, SafetyCounts(200, 7, 0.0), 1.0, filters, deployed)
    expected = {
        "train_repairs": 7.0,
        "train_fallbacks": 30.0,
        "train_backups": 3.0,
        "final_return": 30.0,
        "final_unsafe_states": 5.0,
        "final_min_h": -0.25,
        "final_successes": 3.0,
        "final_safe_success": 0.0,
        "final_deployed_safe_success": 0.0,
        "final_deployed_unsafe_states": 3.0,
    }
    assert {k: summary[f"summary/{k}"] for k in expected} == expected
    safe = job.summarise(history, SafetyCounts(200, 7, 0.0), 1.0, filters, _evaluation([1.0], [0], [0.1]))
    assert (
        safe["summary/final_deployed_safe_success"] == 1.0
        and safe["summary/final_deployed_unsafe_states"] == 0.0
    )


def _row(**numbers) -> dict:
    row = {"steps_to_first_safe_success": NAN, "wall_s": 12.4, "train_unsafe_visits": 37.0, "grid_starts": 21}
    row |= {"final_successes": 21.0, "final_success": 1.0, "final_safe_success": 0.0, "final_return": 88.31}
    row |= {"final_unsafe_states": 40.0} | dict.fromkeys(FILTERED, NAN)
    return row | numbers


def test_a_runs_outcome_line_states_its_headline_numbers():
    """A run that succeeds from every start through the unsafe set and never safely during training: "never", "no";
    behind a filter, its counters and the deployed verdict."""
    name = job.Job("mountain_car", "sac", "penalty", 0)
    line = job.outcome_line(name, "abc", "sqlite:///x.db", "baselines", _row())
    assert line == (
        "run abc (mountain_car sac penalty seed=0) FINISHED [12 s]: first safe success never, training unsafe "
        "visits 37; final: 21/21 starts succeed, safe success no, return 88.3, unsafe states 40 | store "
        "sqlite:///x.db, experiment baselines"
    )
    filtered = _row(steps_to_first_safe_success=4000.0, final_safe_success=1.0, train_repairs=3.0)
    filtered |= {"train_fallbacks": 5.0, "train_backups": 2.0, "final_deployed_safe_success": 0.0}
    line = job.outcome_line(name, "abc", "sqlite:///x.db", "baselines", filtered)
    assert "first safe success 4000," in line and "safe success yes, return" in line
    assert "; filter: 3 repairs, 5 fallbacks (2 backup), deployed behind it: safe success no | store" in line
