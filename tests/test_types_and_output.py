"""Core types and the <think>/<answer> structured output."""

from __future__ import annotations

import math

import numpy as np
import pytest

from mobilevla.schema import (
    FormatError,
    format_output,
    format_step_answer,
    is_well_formed,
    parse_nav_answer,
    parse_output,
    parse_step_answer,
)
from mobilevla.types import (
    BehaviorVocab,
    CameraIntrinsics,
    NavCommand,
    Observation,
    TaskAction,
    VelocityLimits,
)


def test_default_vocab_is_the_authors_order():
    v = BehaviorVocab()
    assert v.to_list() == ["locomotion", "stop", "stand", "sit", "crawl", "unload", "reach", "grasp", "lift", "transport", "place"]
    assert v.index("crawl") == 4 and v.name(10) == "place"
    assert BehaviorVocab.from_list(v.to_list()) == v
    assert BehaviorVocab(["stop", "locomotion"]) != v


def test_vocab_rejects_bad_names():
    with pytest.raises(ValueError, match="duplicate"):
        BehaviorVocab(["stop", "stop"])
    with pytest.raises(ValueError, match="lower-case"):
        BehaviorVocab(["Stop"])
    with pytest.raises(ValueError):
        BehaviorVocab([])
    with pytest.raises(KeyError, match="unknown behavior 'fly'"):
        BehaviorVocab().index("fly")


def test_velocity_limits_clamp_and_non_finite():
    lim = VelocityLimits(vx=(-1.0, 1.5), vy=(-0.5, 0.5), omega=(-2.0, 2.0))
    a = lim.clamp(TaskAction(3.0, -1.0, float("nan"), "locomotion"))
    assert a.velocity == (1.5, -0.5, 0.0)
    assert lim.contains(a) and not lim.contains(TaskAction(1.6, 0, 0))
    assert not TaskAction(0, float("inf"), 0).is_finite()


def test_task_action_dict_round_trip():
    a = TaskAction(0.2, -0.1, 0.3, "crawl")
    assert TaskAction.from_dict(a.to_dict()) == a
    with pytest.raises(ValueError, match="3 numbers"):
        TaskAction.from_dict({"velocity": [1, 2], "behavior": "stop"})


def test_intrinsics_from_fov():
    k = CameraIntrinsics.from_fov(128, 128, 58.0)
    assert k.cx == 63.5 and k.fx == k.fy
    assert math.isclose(2 * math.degrees(math.atan(64 / k.fy)), 58.0, rel_tol=1e-9)
    assert CameraIntrinsics.from_dict(k.to_dict()) == k


def test_observation_validates_shapes_and_dtypes():
    rgb = np.zeros((2, 8, 8, 3), np.uint8)
    Observation(rgb=rgb, depth=np.zeros((2, 8, 8), np.float32), points=np.zeros((5, 6), np.float32))
    with pytest.raises(ValueError, match="uint8"):
        Observation(rgb=rgb.astype(np.float32))
    with pytest.raises(ValueError, match="does not match"):
        Observation(rgb=rgb, depth=np.zeros((1, 8, 8), np.float32))
    with pytest.raises(ValueError, match="points"):
        Observation(rgb=rgb, points=np.zeros((5, 2), np.float32))


@pytest.mark.parametrize(
    "text,kind,amount",
    [
        ("move forward 75 cm", "forward", 75),
        ("Move forward 25 centimeters.", "forward", 25),
        ("turn left 30 degrees", "left", 30),
        ("turn right 15 degree", "right", 15),
        ("  stop ", "stop", 0),
        ("STOP.", "stop", 0),
    ],
)
def test_nav_grammar(text, kind, amount):
    c = NavCommand.parse(text)
    assert (c.kind, c.amount) == (kind, amount)
    assert NavCommand.parse(c.text()) == c


@pytest.mark.parametrize("text", ["Move forward.", "turn around", "move forward -5 cm", "turn left 30", "go 3 m", ""])
def test_nav_grammar_rejects(text):
    with pytest.raises(ValueError, match="not a navigation command"):
        NavCommand.parse(text)


def test_nav_to_vlnce_rounding():
    assert NavCommand("forward", 75).to_vlnce_steps() == [1, 1, 1]
    assert NavCommand("forward", 10).to_vlnce_steps() == []  # rounds to zero units
    assert NavCommand("left", 40).to_vlnce_steps() == [2, 2, 2]  # 40/15 = 2.67 -> 3
    assert NavCommand("right", 30).to_vlnce_steps(turn_deg=30) == [3]
    assert NavCommand("stop").to_vlnce_steps() == [0]


def test_parse_output_rules():
    assert parse_output("  <think> a </think>\n<answer> b </answer>\n") == ("a", "b")
    for bad, msg in [
        ("<think>a</think>", "<answer> must appear exactly once"),
        ("<think>a</think><think>b</think><answer>c</answer>", "exactly once"),
        ("<answer>b</answer><think>a</think>", "order"),
        ("<think>a</think>x<answer>b</answer>", "outside"),
        ("<think></think><answer>b</answer>", "empty <think>"),
        ("<think>a</think><answer> </answer>", "empty <answer>"),
    ]:
        with pytest.raises(FormatError, match=msg):
            parse_output(bad)
        assert not is_well_formed(bad)


def test_format_output_round_trip_and_refusals():
    s = format_output("reason", '{"velocity":[0,0,0],"behavior":"stop"}')
    assert parse_output(s) == ("reason", '{"velocity":[0,0,0],"behavior":"stop"}')
    with pytest.raises(FormatError):
        format_output("", "x")
    with pytest.raises(FormatError, match="tag"):
        format_output("a </think> b", "x")


def test_step_answer_round_trip_and_errors():
    a = TaskAction(0.2, -0.0, -0.349, "locomotion")
    text = format_step_answer(a)
    assert text == '{"velocity":[0.2,0.0,-0.35],"behavior":"locomotion"}'
    assert parse_step_answer(text) == TaskAction(0.2, 0.0, -0.35, "locomotion")
    for bad, msg in [
        ("forward", "not JSON"),
        ('{"velocity":[0.2,0],"behavior":"stop"}', "3 numbers"),
        ('{"velocity":[0.2,0,true],"behavior":"stop"}', "bool"),
        ('{"velocity":[0.2,0,0],"behavior":"fly"}', "vocabulary"),
        ('{"velocity":[0.2,0,0]}', "behavior: missing"),
        ("[1,2,3]", "object"),
    ]:
        with pytest.raises(FormatError, match=msg):
            parse_step_answer(bad)
    assert parse_nav_answer("turn left 45 degrees") == NavCommand("left", 45)
    with pytest.raises(FormatError):
        parse_nav_answer("Move forward.")
