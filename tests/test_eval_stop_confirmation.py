"""A stop obeyed only when confirmed (``history.StopConfirmation``): the rule itself, a real tiny
checkpoint whose decoder always says stop played closed-loop in the simulator with and without
it (the episode ends one forward step later, the log says where the stop waited), the
checkpoint config's default, the robot runtime against a real server on loopback applying the
rule the server advertises, and bad counts as clear errors."""

from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from mobilevla.history import StopConfirmation, check_stop_confirmations
from mobilevla.types import TaskAction

GO = TaskAction(0.5, 0.0, 0.2, "locomotion")
STOP = TaskAction.stop()
STEP = TaskAction(1.0, 0.0, 0.0, "locomotion")  # 0.25 m in one 0.25 s control period
ROOT = Path(__file__).resolve().parents[1]


def test_the_first_stops_of_a_run_become_forward_steps_and_any_other_decision_ends_the_run():
    rule = StopConfirmation(1)
    assert [rule(a) for a in (STOP, STOP, GO, STOP, GO, STOP, STOP)] == [STEP, STOP, GO, STEP, GO, STEP, STOP]
    two = StopConfirmation(2, forward_step_m=0.2, control_period_s=0.5)
    short = TaskAction(0.4, 0.0, 0.0, "locomotion")
    assert [two(a) for a in (STOP, STOP, STOP, STOP)] == [short, short, STOP, STOP]
    two(STOP)
    two.reset()  # a new episode: nothing pending
    assert [two(a) for a in (STOP, STOP, STOP)] == [short, short, STOP]
    off = StopConfirmation(0)
    assert [off(a) for a in (STOP, GO)] == [STOP, GO]


@pytest.mark.parametrize("bad", [-1, 1.5, "1", True])
def test_a_bad_count_is_an_error_naming_the_field(bad):
    from mobilevla.deploy.config import RuntimeConfig

    with pytest.raises(ValueError, match=r"^stop_confirmations must be an integer >= 0"):
        StopConfirmation(bad)
    with pytest.raises(ValueError, match=r"^RuntimeConfig.stop_confirmations must be an integer >= 0"):
        RuntimeConfig(stop_confirmations=bad)
    assert check_stop_confirmations(3) == 3 and RuntimeConfig().stop_confirmations is None  # None: the server's


def test_a_step_that_goes_nowhere_is_refused():
    with pytest.raises(ValueError, match="forward_step_m and control_period_s must be > 0"):
        StopConfirmation(1, forward_step_m=0.0)


def _always_stop(path, overrides=()):
    """A real tiny checkpoint whose behavior head puts all its mass on stop."""
    from mobilevla.deploy.testing import build_tiny_checkpoint
    from mobilevla.model.policy import MobileVLAPolicy

    pol = MobileVLAPolicy.from_pretrained(build_tiny_checkpoint(path.with_name("random"), overrides=list(overrides)))
    head = pol.decoder.beh_head if hasattr(pol.decoder, "beh_head") else pol.decoder.joint_head
    k = pol.vocab.names.index("stop") + (0 if hasattr(pol.decoder, "beh_head") else 3)
    with torch.no_grad():
        head[-1].bias[k] = 1e4
    return pol.save_pretrained(path)


@pytest.fixture(scope="module")
def stopper(tmp_path_factory):
    return _always_stop(tmp_path_factory.mktemp("stop") / "ckpt")


@pytest.fixture(scope="module")
def confirming_stopper(tmp_path_factory):
    return _always_stop(tmp_path_factory.mktemp("stop1") / "ckpt", ["model.stop_confirmations=1"])


def _play(ckpt, out, **options):
    from mobilevla.eval.model_policy import run_checkpoint

    run_checkpoint(ckpt, suite="r2r", split="val_unseen", out=out, episodes=2, max_steps=6, batch=2, save_frames=False, **options)
    return [json.loads(line) for line in (out / "episodes.jsonl").read_text().splitlines()]


def test_a_stop_is_obeyed_one_forward_step_later_in_closed_loop(stopper, tmp_path):
    from mobilevla.eval.model_policy import read_traces

    at_once = _play(stopper, tmp_path / "off-val_unseen")
    confirmed = _play(stopper, tmp_path / "on-val_unseen", stop_confirmations=1)
    for a, c in zip(sorted(at_once, key=lambda r: r["episode_id"]), sorted(confirmed, key=lambda r: r["episode_id"])):
        assert a["steps"] == 1 and a["stopped"] and "deferred_stops" not in a
        assert c["steps"] == 2 and c["stopped"] and c["deferred_stops"] == [0]
        assert c["actions"][0] == STEP.to_dict() and c["actions"][1]["behavior"] == "stop"
        assert c["positions"][0] == a["positions"][0]
        moved = math.dist(c["positions"][1], c["positions"][0])
        assert 0.1 < moved < 0.35 or c["collisions"]  # about one 25 cm forward step
        assert len(c["reasoning"]) == 2  # the decision that was deferred is logged like any other
    rows = next(iter(read_traces(tmp_path / "on-val_unseen" / "traces").values()))
    assert rows[0]["deferred_stop"] is True and rows[0]["action"] == STEP.to_dict() and "deferred_stop" not in rows[1]
    # the seed study's table of deferred stops, from these logs
    sys.path.insert(0, str(ROOT / "scripts"))
    try:
        from seed_study import deferred_stop_table
    finally:
        sys.path.remove(str(ROOT / "scripts"))
    summary: dict = {}
    md = deferred_stop_table(tmp_path, "val_unseen", ["on", "off"], summary)
    assert summary["deferred_stops"]["val_unseen"] == {"on": {"episodes_with_deferred_stop": 2, "first_confirmed_next": 2, "deferred_stops": 2}}
    assert "| on | 2 | 2 | 2 |" in md and not any(line.startswith("| off |") for line in md)
    assert deferred_stop_table(tmp_path, "val_unseen", ["off"], {}) == []
    # two confirmations: two steps, then the stop; the first deferred stop counts as said again
    twice = _play(stopper, tmp_path / "twice-val_unseen", stop_confirmations=2)
    assert [(r["steps"], r["deferred_stops"]) for r in twice] == [(3, [0, 1])] * 2
    assert [a["behavior"] for a in twice[0]["actions"]] == ["locomotion", "locomotion", "stop"]
    summary = {}
    deferred_stop_table(tmp_path, "val_unseen", ["twice"], summary)
    assert summary["deferred_stops"]["val_unseen"]["twice"] == {"episodes_with_deferred_stop": 2, "first_confirmed_next": 2,
                                                                 "deferred_stops": 4}


def test_the_checkpoint_config_sets_the_default_and_the_option_overrides_it(confirming_stopper, tmp_path):
    assert [r["steps"] for r in _play(confirming_stopper, tmp_path / "default")] == [2, 2]
    assert [r["steps"] for r in _play(confirming_stopper, tmp_path / "off", stop_confirmations=0)] == [1, 1]


def test_the_runtime_applies_the_rule_the_server_advertises(confirming_stopper):
    from mobilevla.deploy.backends import MobileVLABackend
    from mobilevla.deploy.client import PolicyClient
    from mobilevla.deploy.config import RuntimeConfig, ServerConfig
    from mobilevla.deploy.robots import make_controller
    from mobilevla.deploy.runtime import RobotRuntime
    from mobilevla.deploy.server import run_server_in_thread

    backend = MobileVLABackend.from_checkpoint(str(confirming_stopper))
    assert backend.metadata()["stop_confirmations"] == 1
    with run_server_in_thread(backend, ServerConfig(port=0)) as h:
        ctl = make_controller("sim", robot="go2")
        res = RobotRuntime(ctl, PolicyClient(h.url), "walk to the door", RuntimeConfig(control_rate_hz=0, max_steps=6)).run()
        assert res.metadata["stop_confirmations"] == 1
        assert res.ended_by == "episode_done" and res.steps == 2
        assert ctl.commands == [STEP, STOP] and [r.raw.behavior for r in res.records] == ["stop", "stop"]
        ctl = make_controller("sim", robot="go2")
        res = RobotRuntime(ctl, PolicyClient(h.url), "walk to the door",
                           RuntimeConfig(control_rate_hz=0, max_steps=6, stop_confirmations=0)).run()
        assert res.ended_by == "episode_done" and ctl.commands == [STOP]


def test_eval_run_with_a_bad_count_is_a_clear_error_before_any_episode(stopper, tmp_path):
    out = tmp_path / "run"
    r = subprocess.run([sys.executable, "-m", "mobilevla.cli", "eval", "run", "--checkpoint", str(stopper), "--suite", "r2r",
                        "--episodes", "1", "--max-steps", "2", "--stop-confirmations", "-1", "--out", str(out)],
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "stop_confirmations must be an integer >= 0 (0: every stop is obeyed at once), got -1" in r.stderr, \
        r.stderr[-2000:]
    assert not (out / "episodes.jsonl").exists() or not (out / "episodes.jsonl").read_text().strip()
