"""The data of safe learning (`safelearn.data`): the transition sets' shapes and sums, and the randomized rollouts'
boxes and safety filters, checked against the system stepped by hand."""

from __future__ import annotations

import pytest
import torch

from safelearn.data import Transitions, randomized_rollouts, seed_data
from safelearn.envs.mountain_car import MountainCarEnv
from safelearn.errors import ArgumentError

DT = torch.float64
ENV = MountainCarEnv()  # h = x1 + 0.8, actions in [-1, 1], Euler steps of dt = 1
ACROSS = ([-0.9, -0.02], [-0.7, 0.02])  # a start box across the barrier x1 = -0.8


def test_an_empty_transition_set_has_the_shapes_data_is_added_to():
    """n = 2 states, m = 1 action: X and Ẋ (0, 2), U (0, 1); adding data to it gives the data."""
    empty = Transitions.empty(2, 1)
    assert [tuple(t.shape) for t in empty] == [(0, 2), (0, 1), (0, 2)] and len(empty) == 0
    data = Transitions(
        torch.ones(3, 2, dtype=DT), torch.zeros(3, 1, dtype=DT), torch.full((3, 2), 2.0, dtype=DT)
    )
    total = empty + data + data
    assert len(total) == 6 and all(
        torch.equal(t, torch.cat([d, d])) for t, d in zip(total, data, strict=True)
    )


def test_a_start_box_inverted_in_one_coordinate_is_refused():
    with pytest.raises(ArgumentError, match="start box"):
        randomized_rollouts(ENV, 10, [-0.5, 0.01], [-0.4, -0.01], 5, 1, 0)


def test_safe_next_keeps_only_transitions_into_safe_states():
    """From a box across the barrier, safe starts alone still step into the unsafe set; with safe_next no kept
    transition does, and the seed data (both filters) start and end safe: x' = x + dt·ẋ."""
    starts_only = randomized_rollouts(ENV, 200, *ACROSS, 10, 2, 0, safe_start=True)
    assert ENV.is_safe(starts_only.X).all() and not ENV.is_safe(starts_only.Xnext).all()
    both = randomized_rollouts(ENV, 200, *ACROSS, 10, 2, 0, safe_start=True, safe_next=True)
    assert ENV.is_safe(both.X).all() and ENV.is_safe(both.Xnext).all()
    data = seed_data(ENV, 200, *ACROSS, 10, 2, 0)
    assert ENV.is_safe(data.X).all() and ENV.is_safe(data.X + ENV.dt * data.Xdot).all()


def test_actions_are_drawn_from_the_policy_box_and_recorded_as_applied():
    """A policy box wider than the action box [-1, 1]: the recorded actions are the clipped ones the system applied
    (x' = the system's step under them); a lower bound alone, 0.5, keeps the upper bound of the action box."""
    wide = randomized_rollouts(ENV, 100, [-0.6, 0.0], [-0.4, 0.0], 10, 1, 0, [-3.0], [3.0])
    assert (wide.U.abs() <= 1.0).all() and (wide.U.abs() == 1.0).float().mean() > 0.5  # 2/3 of draws clip
    assert torch.equal(wide.Xnext, ENV.next_state(wide.X, wide.U))
    upper = randomized_rollouts(ENV, 100, [-0.6, 0.0], [-0.4, 0.0], 10, 1, 0, policy_low=[0.5])
    assert (upper.U >= 0.5).all() and (upper.U <= 1.0).all() and upper.U.max() > 0.9


def test_a_box_with_no_usable_transition_is_given_up_after_its_segment_budget_exactly():
    """From a start box wholly in the unsafe set (x1 < −0.8) with safe_start nothing is usable: the rollouts
    give up after 20·(n // segment + 1) whole segments, stepped in full (here 20·(10 // 5 + 1)·5 = 300 steps),
    and say so, naming the count gathered and the budget."""
    env = MountainCarEnv()
    steps = []
    transition = env.transition
    env.transition = lambda x, u: steps.append(1) or transition(x, u)
    with pytest.raises(RuntimeError, match="gathered only 0 of 10 usable transitions in 60 segments"):
        randomized_rollouts(env, 10, [-1.0, 0.0], [-0.95, 0.0], 5, 1, 0, safe_start=True)
    assert len(steps) == 300
