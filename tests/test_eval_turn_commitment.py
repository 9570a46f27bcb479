"""A turn on the spot that keeps its direction (``history.TurnCommitment``): the rule itself, a
real tiny checkpoint made to dither (its decoder turns on the spot right, right, left, left, ...)
played closed-loop in the simulator with and without it, the checkpoint config's default, the
robot runtime against a real server on loopback applying the rule the server advertises, and bad
values as clear errors."""

from __future__ import annotations

import math

import pytest
import torch

from mobilevla.history import TurnCommitment, check_turn_commitment
from mobilevla.types import TaskAction

RIGHT = TaskAction(0.0, 0.0, -1.6, "locomotion")
LEFT = TaskAction(0.0, 0.0, 1.6, "locomotion")
WALK_LEFT = TaskAction(0.6, 0.0, 1.6, "locomotion")  # a turn while walking: not on the spot
STOP = TaskAction.stop()


def test_a_turn_on_the_spot_the_other_way_is_executed_in_the_direction_under_way():
    rule = TurnCommitment(True)
    assert [rule(a) for a in (RIGHT, RIGHT, LEFT, LEFT, RIGHT)] == [RIGHT] * 5
    # anything else ends the commitment, and the next turn on the spot chooses again
    assert [rule(a) for a in (WALK_LEFT, LEFT, RIGHT, STOP, RIGHT, LEFT)] == [WALK_LEFT, LEFT, LEFT, STOP, RIGHT, RIGHT]
    slow = TaskAction(0.0, 0.0, 0.2, "locomotion")  # under turn_rate_rad_s: not a turn
    assert rule(slow) == slow and rule(LEFT) == LEFT
    rule.reset()  # a new episode: no turn under way
    assert rule(RIGHT) == RIGHT
    off = TurnCommitment(False)
    assert [off(a) for a in (RIGHT, LEFT, RIGHT)] == [RIGHT, LEFT, RIGHT]


def test_after_a_full_circle_on_the_spot_the_policy_chooses_again():
    rule = TurnCommitment(True, control_period_s=0.25)  # 1.6 rad/s: 0.4 rad a decision, 2 pi after 16
    executed = [rule(LEFT if i % 2 else RIGHT) for i in range(20)]
    assert [a.omega for a in executed[:16]] == [-1.6] * 16
    assert executed[16] == RIGHT and executed[17] == RIGHT  # the 17th decision chooses again: right, kept
    rule = TurnCommitment(True, control_period_s=0.25)
    assert [rule(a).omega for a in [RIGHT] * 16 + [LEFT, RIGHT]] == [-1.6] * 16 + [1.6, 1.6]


@pytest.mark.parametrize("bad", [1, "yes", None])
def test_a_bad_switch_is_an_error_naming_the_field(bad):
    from mobilevla.deploy.config import RuntimeConfig

    with pytest.raises(ValueError, match=r"^TurnCommitment.enabled must be true or false"):
        TurnCommitment(bad)
    if bad is not None:  # None is the runtime's "the server's"
        with pytest.raises(ValueError, match=r"^RuntimeConfig.turn_commitment must be true or false"):
            RuntimeConfig(turn_commitment=bad)
    assert check_turn_commitment(True) is True and RuntimeConfig().turn_commitment is None
    with pytest.raises(ValueError, match="must be > 0"):
        TurnCommitment(True, control_period_s=0.0)


def _dithering(pol):
    """The policy's decoder made to turn on the spot right twice, then left twice, and so on:
    it says locomotion at (0, 0, -1.6) whatever it reads, and a forward hook flips the turn's
    sign on alternate pairs of decisions (one decoder call each). Returns the list of signs it produced."""
    separate = hasattr(pol.decoder, "beh_head")
    head = pol.decoder.loc_head if separate else pol.decoder.joint_head
    beh = pol.decoder.beh_head if separate else pol.decoder.joint_head
    k = pol.vocab.names.index("locomotion") + (0 if separate else 3)
    with torch.no_grad():
        head[-1].weight.zero_()
        head[-1].bias.zero_()
        head[-1].bias[:3] = torch.tensor([0.0, 0.0, -1.6])
        beh[-1].weight.zero_()
        beh[-1].bias[k] = 1e4
    produced: list[int] = []

    def flip(module, inputs, output):
        out = output.clone()  # (rows, 3 + K): one decision, its rows padded to a batch-invariant call
        sign = -1 if (len(produced) // 2) % 2 == 0 else 1
        out[:, 2] = out[:, 2].abs() * sign
        produced.append(sign)
        return out

    head[-1].register_forward_hook(flip)
    return produced


@pytest.fixture()
def dithering_policy(tmp_path):
    from mobilevla.deploy.testing import build_tiny_checkpoint
    from mobilevla.model.policy import MobileVLAPolicy

    pol = MobileVLAPolicy.from_pretrained(build_tiny_checkpoint(tmp_path / "ckpt"))
    return pol, _dithering(pol)


def _play(pol, tmp_path, steps=8, **options):
    from mobilevla.eval.model_policy import CheckpointPolicy
    from mobilevla.eval.runner import play_episode
    from mobilevla.experiments.episodes import tiny_vln_episodes
    from mobilevla.experiments.presets import PRESETS
    from mobilevla.tasks.suites import make_env

    ep = tiny_vln_episodes("r2r", "val_unseen", 1, PRESETS["smoke"])[0]
    env = make_env("go2", image_size=pol.cfg.model.image_size, render=True)
    try:
        return play_episode(env, CheckpointPolicy(model=pol, trace_dir=str(tmp_path / "traces"), **options), ep, max_steps=steps)
    finally:
        env.close()


def test_a_dithering_policy_keeps_turning_one_way_in_closed_loop(dithering_policy, tmp_path):
    from mobilevla.eval.model_policy import read_traces

    pol, produced = dithering_policy
    free = _play(pol, tmp_path / "off")
    assert [int(math.copysign(1, a["velocity"][2])) for a in free["actions"]] == [-1, -1, 1, 1, -1, -1, 1, 1]
    assert "committed_turns" not in free
    produced.clear()
    kept = _play(pol, tmp_path / "on", turn_commitment=True)
    assert produced == [-1, -1, 1, 1, -1, -1, 1, 1]  # the model dithered as before
    assert [a["velocity"][2] for a in kept["actions"]] == pytest.approx([-1.6] * 8, abs=1e-5)
    assert kept["committed_turns"] == [2, 3, 6, 7]
    assert kept["positions"][0] == free["positions"][0]
    rows = next(iter(read_traces(tmp_path / "on" / "traces").values()))
    assert [bool(r.get("committed_turn")) for r in rows] == [False, False, True, True, False, False, True, True]
    assert all(r["action"]["velocity"][2] < 0 for r in rows)  # the trace, like the history, holds the turn taken


def test_the_checkpoint_config_sets_the_default_and_the_option_overrides_it(tmp_path):
    from mobilevla.deploy.testing import build_tiny_checkpoint
    from mobilevla.model.policy import MobileVLAPolicy

    pol = MobileVLAPolicy.from_pretrained(build_tiny_checkpoint(tmp_path / "ckpt", overrides=["model.turn_commitment=true"]))
    produced = _dithering(pol)
    assert _play(pol, tmp_path / "default", steps=4)["committed_turns"] == [2, 3]
    produced.clear()
    assert "committed_turns" not in _play(pol, tmp_path / "off", steps=4, turn_commitment=False)


def test_the_runtime_applies_the_rule_the_server_advertises(tmp_path):
    from mobilevla.deploy.backends import MobileVLABackend
    from mobilevla.deploy.client import PolicyClient
    from mobilevla.deploy.config import RuntimeConfig, ServerConfig
    from mobilevla.deploy.robots import make_controller
    from mobilevla.deploy.runtime import RobotRuntime
    from mobilevla.deploy.server import run_server_in_thread
    from mobilevla.deploy.testing import build_tiny_checkpoint

    backend = MobileVLABackend.from_checkpoint(str(build_tiny_checkpoint(tmp_path / "ckpt", overrides=["model.turn_commitment=true"])))
    assert backend.metadata()["turn_commitment"] is True
    produced = _dithering(backend.policy)
    with run_server_in_thread(backend, ServerConfig(port=0)) as h:
        ctl = make_controller("sim", robot="go2")
        res = RobotRuntime(ctl, PolicyClient(h.url), "walk to the door", RuntimeConfig(control_rate_hz=0, max_steps=4)).run()
        assert res.metadata["turn_commitment"] is True and res.steps == 4
        assert produced == [-1, -1, 1, 1]
        assert [c.omega < 0 for c in ctl.commands] == [True] * 4
        produced.clear()
        ctl = make_controller("sim", robot="go2")
        RobotRuntime(ctl, PolicyClient(h.url), "walk to the door",
                     RuntimeConfig(control_rate_hz=0, max_steps=4, turn_commitment=False)).run()
        assert [c.omega < 0 for c in ctl.commands] == [True, True, False, False]
