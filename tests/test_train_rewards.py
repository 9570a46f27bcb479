"""R_mov / R_beh / R_fmt against hand-computed values, the zero-vector cases included."""

import math

import pytest

from mobilevla.train.rewards import (
    RewardConfig,
    behavior_reward,
    command_cosine,
    format_reward,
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
