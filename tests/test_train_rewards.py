"""R_mov / R_beh / R_fmt / R_goal against hand-computed values, the zero-vector cases included."""

import math

import pytest

from mobilevla.train.rewards import (
    RewardConfig,
    behavior_reward,
    command_cosine,
    GoalClaim,
    format_reward,
    goal_claim,
    goal_reward,
    movement_reward,
    score,
)

GOOD = '<think>The chair is ahead.</think><answer>{"velocity":[0.2,0.0,0.0],"behavior":"locomotion"}</answer>'


def test_command_cosine_values():
    assert command_cosine((1, 0, 0), (2, 0, 0)) == pytest.approx(1.0)
    assert command_cosine((1, 0, 0), (0, 1, 0)) == pytest.approx(0.0)
    assert command_cosine((1, 0, 0), (-3, 0, 0)) == pytest.approx(-1.0)
    assert command_cosine((1, 0, 1), (1, 0, 0)) == pytest.approx(1 / math.sqrt(2))
    # normalisation changes the angle: s_omega = 2 halves the yaw component
    assert command_cosine((1, 0, 2), (1, 0, 0), s_v=1.0, s_omega=2.0) == pytest.approx(1 / math.sqrt(2))
    assert command_cosine((1, 0, 1), (1, 0, 0), s_omega=2.0) == pytest.approx(1 / math.sqrt(1.25))


def test_command_cosine_zero_vector_cases():
    assert command_cosine((0, 0, 0), (0, 0, 0)) == 1.0  # correct stand-still
    assert command_cosine((0, 0, 0), (0.3, 0, 0)) == 0.0  # stops when it should move
    assert command_cosine((0.3, 0, 0.1), (0, 0, 0)) == 0.0  # moves when it should stop
    assert command_cosine((1e-9, 0, 0), (0, 0, 0)) == 1.0  # below the zero tolerance
    assert command_cosine((float("nan"), 0, 0), (1, 0, 0)) == 0.0
    with pytest.raises(ValueError):
        command_cosine((1, 0, 0), (1, 0, 0), s_v=0.0)


def test_trl_style_reward_functions_return_float_or_none():
    comps = [GOOD, "no tags", GOOD, GOOD]
    mov = movement_reward(
        comps,
        pred_velocity=[(0.2, 0, 0), (0.2, 0, 0), None, (0, 0, 1)],
        target_velocity=[(0.5, 0, 0), None, (0.5, 0, 0), (0, 0, 0)],
    )
    assert mov == [pytest.approx(1.0), None, 0.0, 0.0]
    beh = behavior_reward(
        comps, pred_behavior=["stop", "stop", None, "crawl"], target_behavior=["stop", None, "stop", "sit"]
    )
    assert beh == [1.0, None, 0.0, 0.0]
    assert format_reward(comps) == [1.0, 0.0, 1.0, 1.0]
    with pytest.raises(KeyError, match="pred_velocity"):
        movement_reward(comps, target_velocity=[None] * 4)
    with pytest.raises(ValueError, match="entries"):
        behavior_reward(comps, pred_behavior=["stop"], target_behavior=["stop"])


def test_reward_config_switches_and_weights():
    names, fns, ws = RewardConfig().functions()
    assert names == ["mov", "beh", "fmt"] and ws == [1.0, 1.0, 0.2]
    names, _, ws = RewardConfig(use_mov=False, lambda_fmt=0.5).functions()
    assert names == ["beh", "fmt"] and ws == [1.0, 0.5]
    with pytest.raises(ValueError):
        RewardConfig(use_mov=False, use_beh=False, use_fmt=False).functions()
    names, cols, ws = score(
        [GOOD], RewardConfig(s_omega=2.0),
        pred_velocity=[(1, 0, 2)], target_velocity=[(1, 0, 0)], pred_behavior=["stop"], target_behavior=["stop"],
    )
    assert cols[0][0] == pytest.approx(1 / math.sqrt(2)) and cols[1] == [1.0] and cols[2] == [1.0]


def _think(claim: str) -> str:
    return f'<think>Now: stop next to the green stool. {claim} I am in the office.</think><answer>stop</answer>'


def test_goal_claim_reads_the_template_sentence():
    assert goal_claim(_think("The goal is not in view yet.")) == GoalClaim(False)
    assert goal_claim(_think("The goal is not close yet: the green stool is 4.5 m ahead.")) == GoalClaim(False)
    assert goal_claim(_think("The goal is in sight: the Green  Stool, 5.3 m ahead to the right.")) == GoalClaim(True, "green stool", 5.3)
    assert goal_claim(_think("The goal is in view: the brown table, 1 m straight ahead.")) == GoalClaim(True, "brown table", 1.0)
    assert goal_claim(_think("The goal is here, so I stop.")) is None
    assert goal_claim("no claim at all") is None and goal_claim(None) is None


def test_goal_reward_hand_checked():
    near = goal_claim(_think("The goal is in view: the green stool, 1.5 m straight ahead."))
    far = goal_claim(_think("The goal is in view: the green stool, 5 m straight ahead."))
    comps = [
        _think("The goal is in view: the green stool, 1.5 m straight ahead."),  # against far: 1 - 3.5 / 5
        _think("The goal is in view: the green stool, 5 m ahead to the left."),  # against far: exact
        _think("The goal is in view: the green stool, 0.5 m straight ahead."),  # against near: 1 - 1.0 / 1.5
        _think("The goal is in view: the gray sofa, 1.5 m straight ahead."),  # another object
        _think("The goal is not in sight yet."),  # against far: the other claim
        _think("The goal is not in view yet."),  # against "not": right
        _think("I walk on."),  # no claim
        _think("The goal is in view: the green stool, 9 m straight ahead."),  # against near: below 0, clipped
        _think("anything"),  # the reference states no claim
    ]
    targets = [far, far, near, near, far, GoalClaim(False), far, near, None]
    got = goal_reward(comps, target_goal_claim=targets)
    assert got == [pytest.approx(0.3), 1.0, pytest.approx(1 / 3), 0.0, 0.0, 1.0, 0.0, 0.0, None]
    # the distance error is relative to max(d*, 1 m): 0.2 m wrong on a goal 0.4 m away loses 0.2
    tiny = GoalClaim(True, "green stool", 0.4)
    assert goal_reward([_think("The goal is in view: the green stool, 0.6 m ahead.")], target_goal_claim=[tiny]) == [pytest.approx(0.8)]
    with pytest.raises(KeyError, match="target_goal_claim"):
        goal_reward(comps)


def test_goal_reward_is_off_unless_asked():
    assert "goal" not in RewardConfig().functions()[0]
    names, _, ws = RewardConfig(use_goal=True, lambda_goal=0.5).functions()
    assert names == ["mov", "beh", "fmt", "goal"] and ws == [1.0, 1.0, 0.2, 0.5]
    names, _, _ = RewardConfig(use_mov=False, use_beh=False, use_fmt=False, use_goal=True).functions()
    assert names == ["goal"]
