"""The deterministic parsing interface: answer text -> TaskAction."""

import math

import pytest

from mobilevla.model.parsing import nav_to_action, parse_action
from mobilevla.types import BehaviorVocab, NavCommand, TaskAction


def test_strict_step_payload():
    r = parse_action('{"velocity":[0.2,-0.1,0.3],"behavior":"crawl"}')
    assert r.ok and r.kind == "step" and r.action == TaskAction(0.2, -0.1, 0.3, "crawl")


@pytest.mark.parametrize(
    "text,expected",
    [
        ("move forward 75 cm", TaskAction(0.75, 0.0, 0.0, "locomotion")),
        ("turn left 90 degrees", TaskAction(0.0, 0.0, math.pi / 2, "locomotion")),
        ("turn right 30 degrees", TaskAction(0.0, 0.0, -math.pi / 6, "locomotion")),
        ("stop", TaskAction.stop()),
        ("Move Forward 25 cm.", TaskAction(0.25, 0.0, 0.0, "locomotion")),
    ],
)
def test_nav_grammar(text, expected):
    r = parse_action(text)
    assert r.ok and r.kind == "nav"
    assert r.action.behavior == expected.behavior
    for a, b in zip(r.action.velocity, expected.velocity):
        assert a == pytest.approx(b)


def test_nav_period_scales_velocity():
    a = nav_to_action(NavCommand("forward", 50), nav_period_s=0.5)
    assert a.vx == pytest.approx(1.0)
    assert parse_action("turn left 45 degrees", nav_period_s=2.0).action.omega == pytest.approx(math.pi / 8)
    with pytest.raises(ValueError):
        nav_to_action(NavCommand("forward", 50), nav_period_s=0)


@pytest.mark.parametrize(
    "text,kind,action",
    [
        ('<think>go</think><answer>{"velocity":[0.1,0,0],"behavior":"locomotion"}</answer>', "step_lenient", TaskAction(0.1, 0, 0)),
        ('<answer>{"velocity":[0.1,0,0.2]}', "step_lenient", TaskAction(0.1, 0, 0.2, "locomotion")),  # cut off, no behavior
        ('I will do {"velocity": [0.3, 0.0, 0.0], "behavior": "stand"} now', "step_lenient", TaskAction(0.3, 0, 0, "stand")),
        ("I think I should turn left 15 degrees here", "nav_lenient", TaskAction(0, 0, math.radians(15))),
    ],
)
def test_lenient_fallbacks(text, kind, action):
    r = parse_action(text)
    assert r.ok and r.kind == kind
    assert r.action.behavior == action.behavior
    for a, b in zip(r.action.velocity, action.velocity):
        assert a == pytest.approx(b)


@pytest.mark.parametrize(
    "text,reason",
    [
        ("", "no navigation command"),
        ("go over there", "no navigation command"),
        ('{"velocity":[0.1,0.0],"behavior":"locomotion"}', "no navigation command"),  # 2 numbers
        ('{"velocity":[true,0,0],"behavior":"locomotion"}', "finite numbers"),
        ('{"velocity":[0.1,0,0],"behavior":"fly"}', "'fly' is not in the vocabulary"),
        ('{"velocity":[1e999,0,0],"behavior":"locomotion"}', "finite"),
        ("move forward -5 cm", "no navigation command"),
    ],
)
def test_failures_stop_with_a_reason(text, reason):
    r = parse_action(text)
    assert not r.ok and r.kind == "failed"
    assert r.action == TaskAction.stop()
    assert reason in r.error


def test_custom_vocab_and_non_string():
    v = BehaviorVocab(["locomotion", "stop", "jump"])
    assert parse_action('{"velocity":[0,0,0],"behavior":"jump"}', v).action.behavior == "jump"
    assert not parse_action('{"velocity":[0,0,0],"behavior":"crawl"}', v).ok
    r = parse_action(None)  # type: ignore[arg-type]
    assert not r.ok and "string" in r.error
