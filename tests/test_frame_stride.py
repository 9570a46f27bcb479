"""RGB history frames some steps apart (``model.rgb_frame_stride``, ``history.frame_steps``): the
steps picked, the frame buffer that the evaluation, closed-loop training and the robot runtime
keep, the robot runtime's preprocessor reading the stride from the server's observation spec, and
bad strides as clear errors. That the data engine's records and the evaluation path build the
same inputs with a stride is tests/test_eval_input_parity.py."""

from __future__ import annotations

from collections import deque

import numpy as np
import pytest
import torch

from mobilevla.history import FrameHistory, check_frame_stride, frame_steps


def test_the_frames_are_stride_steps_apart_and_the_first_stands_in_before_the_start():
    assert [frame_steps(t, 2, 4) for t in (0, 3, 4, 9)] == [[0, 0], [0, 3], [0, 4], [5, 9]]
    assert frame_steps(10, 3, 4) == [2, 6, 10]
    assert [frame_steps(t, 2) for t in (0, 1, 5)] == [[0, 0], [0, 1], [4, 5]]
    buf = FrameHistory(2, stride=4)
    assert buf.selected() == []
    seen = []
    for t in range(10):
        buf.push(t)
        seen.append(buf.selected())
    assert seen == [frame_steps(t, 2, 4) for t in range(10)]
    assert len(buf) == 5  # (frames - 1) * stride + 1 kept
    buf.reset()
    buf.push("a")
    assert buf.selected() == ["a", "a"]


def test_stride_one_is_the_last_frames_with_the_first_repeated_as_before():
    buf, old = FrameHistory(3), deque(maxlen=3)
    for t in range(6):
        buf.push(t)
        if not old:  # the robot runtime's former buffer: the first frame fills the history
            old.extend([t] * 3)
        else:
            old.append(t)
        assert buf.selected() == list(old)


@pytest.mark.parametrize("bad", [0, -1, 1.5, "2", True])
def test_a_bad_stride_is_an_error_naming_the_field(bad):
    from mobilevla.data.config import DataConfig
    from mobilevla.deploy.preprocess import Preprocessor

    with pytest.raises(ValueError, match=r"^rgb_frame_stride must be an integer >= 1"):
        check_frame_stride(bad)
    with pytest.raises(ValueError, match=r"^data.frame_stride must be an integer >= 1"):
        DataConfig(frame_stride=bad)
    spec = {"rgb": {"dtype": "uint8", "shape": [2, 8, 8, 3], "required": True, "frame_stride": bad}}
    with pytest.raises(ValueError, match=r"^observation_spec.rgb.frame_stride must be an integer >= 1"):
        Preprocessor(spec)
    with pytest.raises(ValueError, match="frames must be an integer >= 1"):
        FrameHistory(0)


def test_the_server_advertises_the_stride_and_the_robot_side_sends_those_frames(tmp_path):
    from mobilevla.deploy.backends import MobileVLABackend
    from mobilevla.deploy.preprocess import Preprocessor
    from mobilevla.deploy.testing import build_tiny_checkpoint
    from mobilevla.types import Observation

    plain = MobileVLABackend.from_checkpoint(str(build_tiny_checkpoint(tmp_path / "plain"))).metadata()
    assert "frame_stride" not in plain["observation_spec"]["rgb"]  # 1: consecutive, as before
    meta = MobileVLABackend.from_checkpoint(str(build_tiny_checkpoint(tmp_path / "s4", overrides=["model.rgb_frame_stride=4"]))).metadata()
    spec = meta["observation_spec"]
    assert spec["rgb"]["frame_stride"] == 4
    T, S = spec["rgb"]["shape"][:2]
    pre = Preprocessor(spec)
    sent = []
    for t in range(9):
        rgb = np.full((1, S, S, 3), t, np.uint8)
        depth = np.full((1, S, S), float(t), np.float32)
        wire = pre(Observation(rgb=rgb, depth=depth, timestamp=float(t)))
        assert wire["rgb"].shape == (T, S, S, 3)
        sent.append([int(f[0, 0, 0]) for f in wire["rgb"]])
        assert [int(f[0, 0]) for f in wire["depth"]] == sent[-1]
    assert sent == [frame_steps(t, T, 4) for t in range(9)]
    pre.reset()
    assert [int(f[0, 0, 0]) for f in pre(Observation(rgb=np.full((1, S, S, 3), 7, np.uint8)))["rgb"]] == [7] * T


def test_each_robot_run_starts_with_no_frames_of_the_run_before(tmp_path):
    from mobilevla.deploy.backends import MobileVLABackend
    from mobilevla.deploy.client import PolicyClient
    from mobilevla.deploy.config import RuntimeConfig, ServerConfig
    from mobilevla.deploy.robots import make_controller
    from mobilevla.deploy.runtime import RobotRuntime
    from mobilevla.deploy.server import run_server_in_thread
    from mobilevla.deploy.testing import build_tiny_checkpoint

    backend = MobileVLABackend.from_checkpoint(str(build_tiny_checkpoint(tmp_path / "s4", overrides=["model.rgb_frame_stride=4"])))
    pol = backend.policy  # made to walk whatever it sees, so that no run ends at a stop
    head = pol.decoder.beh_head if hasattr(pol.decoder, "beh_head") else pol.decoder.joint_head
    k = pol.vocab.names.index("locomotion") + (0 if hasattr(pol.decoder, "beh_head") else 3)
    with torch.no_grad():
        head[-1].bias[k] = 1e4
    with run_server_in_thread(backend, ServerConfig(port=0)) as h:
        rt = RobotRuntime(make_controller("sim", robot="go2"), PolicyClient(h.url), "walk to the door",
                          RuntimeConfig(control_rate_hz=0, max_steps=6))
        assert rt.run().steps == 6 and len(rt.preprocessor._rgb) == 5  # (2 - 1) * 4 + 1 frames kept
        rt.config = RuntimeConfig(control_rate_hz=0, max_steps=2)
        assert rt.run().steps == 2 and len(rt.preprocessor._rgb) == 2  # only this run's
