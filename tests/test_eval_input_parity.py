"""Input parity: at every state of a recorded training trajectory, the evaluation path
(simulator observation -> checkpoint policy -> processor) builds the same model inputs as the
data engine's training record of that step: RGB frames, depth, points, history and prompt tokens;
for the object-list variant (model.perception=object_list) the simulator's object list too; and
with frames four steps apart (model.rgb_frame_stride=4) the same frames on both paths."""

from __future__ import annotations

import json

import pytest
import torch

from mobilevla.types import PolicyOutput


@pytest.mark.slow
@pytest.mark.parametrize("perception, stride", [("sensors", 1), ("object_list", 1), ("sensors", 4)])
def test_evaluation_builds_the_training_records_inputs(tmp_path, perception, stride):
    from mobilevla.config import load_config
    from mobilevla.data.config import DataConfig
    from mobilevla.data.engine import generate, load_sources
    from mobilevla.experiments.episodes import tiny_vln_episodes
    from mobilevla.experiments.presets import DEMO_MODEL, PRESETS
    from mobilevla.eval.model_policy import CheckpointPolicy, make_render_env
    from mobilevla.model import MobileVLAPolicy
    from mobilevla.schema import CoTRecord
    from mobilevla.sim.expert import record_expert_trajectory
    from mobilevla.tasks.suites import after_reset
    from mobilevla.trajectory import Trajectory

    p = PRESETS["quick"]
    ep = tiny_vln_episodes("r2r", "train", 1, p)[0]
    env = make_render_env("go2", p.image_size)
    try:
        record_expert_trajectory(env, ep.spec, tmp_path / "traj", suite="r2r", visible_stop_m=p.expert_visible_stop_m)
        traj = Trajectory.load(tmp_path / "traj")
        res = generate(load_sources([str(tmp_path / "traj")]), tmp_path / "data", DataConfig(mix={"step": 1.0}, object_list=perception == "object_list",
                                                                             frame_stride=stride),
                       progress=False)
        records = {}
        for line in res.dataset.read_text().splitlines():
            r = CoTRecord.from_dict(json.loads(line))
            if "-step-" in r.id:
                records[int(r.id.rsplit("-", 1)[1])] = r
        assert len(records) >= 10

        cfg = load_config("tiny", overrides=[*DEMO_MODEL, f"model.image_size={p.image_size}", f"model.perception={perception}",
                                           f"model.rgb_frame_stride={stride}"])
        model = MobileVLAPolicy.build(cfg, corpus=[r.output for r in records.values()])
        proc = model.processor
        lane = CheckpointPolicy(model=model)
        obs, info = env.reset(options={"episode": ep.spec})
        after_reset(env)
        lane.reset(ep)
        checked = seen_any = 0
        for label in traj.steps:
            k = info["step"]
            assert k == label.step_index
            o, ins, hist = lane.prepare(obs, info)
            live = proc.encode(o, ins, hist)
            if k in records:
                want = proc.encode_record(records[k], root=res.dataset.parent, with_target=False)
                assert model.tokenizer.decode(live["input_ids"]) == model.tokenizer.decode(want["input_ids"]), f"step {k}: prompt"
                assert torch.equal(live["input_ids"], want["input_ids"]), f"step {k}: prompt tokens"
                for key in ("rgb", "depth", "points"):
                    assert torch.allclose(live[key], want[key], atol=1e-6), f"step {k}: {key}"
                if stride > 1 and k >= stride:  # the older frame is the one `stride` steps back, not the last
                    assert [p.rsplit("/", 1)[-1] for p in records[k].observation["rgb"]["paths"][-2:]] == \
                        [f"{k - stride:04d}.png", f"{k:04d}.png"], f"step {k}: frame steps"
                text = model.tokenizer.decode(live["input_ids"])
                if perception == "object_list":
                    assert records[k].observation["objects"] == o.extras["object_list"], f"step {k}: object list"
                    assert "Seen: " in text and not live["rgb"].any(), f"step {k}: the object list replaces the images"
                    seen_any += bool(records[k].observation["objects"]["in_view"])
                else:
                    assert "objects" not in records[k].observation and "Seen: " not in text
                checked += 1
            lane.finish(PolicyOutput("", "", label.action, "", {}, {}, True), obs, info)
            obs, _, term, trunc, info = env.step(label.action)
            if term or trunc:
                break
        assert checked == len(records)
        if perception == "object_list":
            assert seen_any >= 3  # the route passes objects
    finally:
        env.close()
