"""The planar quadrotor's experiments at toy size: two inputs end to end through Experiment 3 with CMA-ES (the
65 starts, the trajectories with both inputs, the figure's panels, the policy artifact), and its experiment files
composing; the thesis systems' trajectory frames and figures keep their columns and their single panel."""

from __future__ import annotations

import io
from pathlib import Path

import pandas as pd
import pytest
import torch
from omegaconf import OmegaConf

from experiments.app import runner
from experiments.app.config import check_command_line
from experiments.app.tracking import MemoryTracker
from experiments.tasks import plots
from experiments.tasks.safe_rl_summary import trajectory_frame
from safelearn.agents import load_policy
from safelearn.agents.affine import AffineActor
from safelearn.agents.episodes import evaluate_policy
from safelearn.envs import PendulumEnv

CONF = Path(__file__).resolve().parents[2] / "conf"
TINY = [
    "episodes=1",
    "horizon=40",
    "task.n_init=40",
    "task.explore_horizon=10",
    "task.success_hold=10",
    "optimizer.generations=1",
    "optimizer.popsize=3",
    "optimizer.starts=1",
    "optimizer.corners=false",
    "+model.iterations=10",
]


@pytest.mark.slow
def test_a_tiny_quadrotor_run_evaluates_65_starts_and_draws_both_inputs():
    (cfg,) = check_command_line(["+experiment=exp3_quadrotor_cma", *TINY])
    ctx, tracker = runner.build(cfg), MemoryTracker()
    summary = runner.build_task(cfg.task)(ctx, tracker)
    assert summary["summary/eval_starts"] == 65.0  # the 64 corners of the hover box and its centre
    frame = pd.read_csv(io.StringIO(tracker.artifacts["trajectories.csv"]))
    assert {f"x{k}" for k in range(6)} | {"u0", "u1"} <= set(frame) and frame["start"].nunique() == 65
    assert frame["u0"].abs().max() <= 1.0 and frame["u1"].notna().any()
    figure = tracker.artifacts["trajectory.png"]
    axes = figure.get_axes()
    labels = [ax.get_ylabel() for ax in axes]
    assert labels[:3] == ["z [m] (height)", "x [m]", "θ [rad] (tilt)"] and labels[3] == "u (thrust)"
    inputs = [line.get_label() for line in axes[3].get_lines() if not line.get_label().startswith("_")]
    assert inputs == ["u1", "u2"]
    actor, _, _ = load_policy(io.BytesIO(tracker.artifacts["policy.pt"]))
    assert isinstance(actor, AffineActor) and actor.m == 2
    x = ctx.env.start_grid([2] * 6, centre=True)
    torch.testing.assert_close(actor.mean_action(x), ctx.optimizer.policy.mean_action(x), rtol=0, atol=0)


@pytest.mark.parametrize("experiment", ["exp1_quadrotor", "explore_quadrotor", "exp3_quadrotor_cma"])
def test_the_quadrotor_experiment_files_compose_on_their_system(experiment):
    (cfg,) = check_command_line([f"+experiment={experiment}"])
    assert cfg.env._target_ == "safelearn.envs.quadrotor2d.Quadrotor2DEnv"
    assert cfg.tracking.experiment == experiment
    sweep = OmegaConf.load(CONF / "experiment" / f"{experiment}.yaml").hydra.sweeper.params
    assert str(sweep.seed) == "0,1,2,3,4"


def test_the_quadrotor_sets_its_own_search_step_and_model_horizon_and_the_others_keep_theirs():
    """geometry.policy_search.sigma0 and model_horizon reach the optimiser and the task on the quadrotor (also
    through exp3_cma env=quadrotor2d, the issue's command); every other system keeps sigma0 = 1 and the episode
    horizon."""
    for overrides in (["+experiment=exp3_quadrotor_cma"], ["+experiment=exp3_cma", "env=quadrotor2d"]):
        (cfg,) = check_command_line(overrides)
        assert cfg.optimizer.sigma0 == 0.05 and cfg.task.model_horizon == 400 and cfg.task.eval_centre
    for overrides in (
        ["+experiment=exp3_cma"],
        ["+experiment=exp3_cartpole_cma"],
        ["+experiment=exp3_pendulum_cma"],
    ):
        (cfg,) = check_command_line(overrides)
        assert cfg.optimizer.sigma0 == 1.0 and cfg.task.model_horizon is None and not cfg.task.eval_centre


def test_a_two_state_systems_trajectories_and_figure_are_as_before():
    """Mountain Car and the pendulum (n = 2) keep the columns start, step, time, state and one panel."""
    env = PendulumEnv()

    class Hold(torch.nn.Module):
        def mean_action(self, x: torch.Tensor) -> torch.Tensor:
            return torch.zeros(x.shape[0], 1, dtype=torch.float64)

    result = evaluate_policy(env, Hold(), env.start_grid([3, 1]), 20)
    frame = trajectory_frame(result, 0, env.dt)
    assert list(frame) == ["start", "step", "time", "state"]
    geometry = {"index": 0, "label": "θ", "goal": None, "range": [0.2, 3.6]}
    figure = plots.trajectories({"seed 0": [frame]}, env, 0, geometry, "pendulum")
    assert len(figure.get_axes()) == 1
