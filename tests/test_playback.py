"""The demonstration played back with no learning (`deploy/playback.py`, `dmil evaluate --playback`): the replay sends
its actions in order; the lookup sends the action of the nearest state within its window ahead, never going back; on
a real Meta-world arm started where the demonstration started, both reproduce it and succeed as it did."""

from __future__ import annotations

import numpy as np
import pytest

from dmil_deploy.data.demos import Demo
from dmil_deploy.deploy.playback import LOOKUP_WINDOW, playback_policy

pytestmark = []


def line_demo(steps: int = 50) -> Demo:
    """A 2-d path along a line, each state's action naming its index."""
    obs = np.stack([np.arange(steps, dtype=np.float64), np.zeros(steps)], axis=1)
    return Demo(obs, np.arange(steps, dtype=np.float32)[:, None].repeat(2, axis=1), {})


def test_replay_sends_the_actions_in_order_then_zero_motion() -> None:
    demo = line_demo(5)
    policy = playback_policy("replay", [demo])
    sent = [policy.act(np.zeros(2))[0][0] for _ in range(7)]
    assert sent == [0, 1, 2, 3, 4, 0, 0]
    policy.reset()
    assert policy.act(np.zeros(2))[0][0] == 0


def test_lookup_takes_the_nearest_state_ahead_and_never_goes_back() -> None:
    policy = playback_policy("lookup", [line_demo()])
    assert policy.act(np.array([3.2, 0.0]))[0][0] == 3
    assert policy.act(np.array([0.0, 0.0]))[0][0] == 3  # behind the last index used: it does not go back
    far = 3 + LOOKUP_WINDOW + 10
    assert policy.act(np.array([far, 0.0]))[0][0] == 3 + LOOKUP_WINDOW - 1  # at most a window ahead a step
    policy.reset()
    assert policy.act(np.array([1.0, 0.0]))[0][0] == 1
    # two demonstrations: the nearest state of either, each keeping its own index
    shifted = Demo(line_demo().observations + np.array([0.0, 5.0]), -line_demo().actions, {})
    both = playback_policy("lookup", [line_demo(), shifted])
    action, which = both.act(np.array([2.0, 4.9]))
    assert which == 1 and action[0] == -2.0


def test_lookup_compares_only_the_dimensions_given() -> None:
    demo = line_demo()
    demo = Demo(np.concatenate([demo.observations, np.full((50, 1), 100.0)], axis=1), demo.actions, {})
    policy = playback_policy("lookup", [demo], dims=np.array([0, 1]))
    assert policy.act(np.array([4.0, 0.0, -7.0]))[0][0] == 4  # the third dimension is not compared


@pytest.mark.sim
@pytest.mark.parametrize("method", ["replay", "lookup"])
def test_playback_from_the_demonstrations_own_start_reproduces_it(method) -> None:
    pytest.importorskip("metaworld")
    from dmil_deploy.envs.metaworld.adapter import MetaworldAdapter
    from dmil_deploy.envs.rollout import ExpertPolicy, run_episode

    adapter = MetaworldAdapter("reach-v3")
    try:
        seed = 12
        expert = run_episode(adapter, ExpertPolicy(adapter), seed, max_steps=150)  # noise-free: actions as executed
        assert expert.success
        demo = Demo(np.stack(expert.observations), np.stack(expert.actions), {})
        played = run_episode(adapter, playback_policy(method, [demo]), seed, max_steps=150)
        assert played.first_success == expert.first_success
        np.testing.assert_array_equal(np.stack(played.actions), demo.actions.astype(np.float32))
    finally:
        adapter.close()
