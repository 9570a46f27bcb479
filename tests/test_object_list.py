"""The object-list diagnosis variant (model.perception=object_list): the simulator's list of
objects in view, stored in records as observation.objects, written into the prompt instead of
the RGB frames; refused where it cannot exist (a record without it, a robot)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from mobilevla.config import load_config
from mobilevla.model import MobileVLAPolicy
from mobilevla.schema import CoTRecord, check_object_list, object_list, object_list_text, sim_extras, validate_file
from mobilevla.types import Observation

SMALL = ["model.hidden_size=32", "model.num_layers=1", "model.intermediate_size=64", "model.vocab_size=300", "model.max_seq_len=256"]


def _sim_objects():
    return [{"object_id": "o2", "category": "sofa", "color": "gray", "room": "living_room", "bearing_rad": -0.7, "distance_m": 3.44},
            {"object_id": "o1", "category": "sink", "color": "white", "room": "kitchen", "bearing_rad": 0.35, "distance_m": 1.23}]


def test_object_list_is_nearest_first_in_degrees_and_reads_as_one_line():
    d = object_list(_sim_objects(), "kitchen")
    assert d == {"room": "kitchen", "in_view": [
        {"category": "sink", "color": "white", "bearing_deg": 20, "distance_m": 1.2},
        {"category": "sofa", "color": "gray", "bearing_deg": -40, "distance_m": 3.4}]}
    assert object_list_text(d) == "Seen: in the kitchen; white sink 1.2 m 20 deg left; gray sofa 3.4 m 40 deg right\n"
    assert object_list_text(object_list([], None)) == "Seen: nothing\n"
    many = [dict(_sim_objects()[0], distance_m=float(k) + 1) for k in range(9)]
    assert len(object_list(many, None)["in_view"]) == 6
    assert sim_extras({"objects_in_view": _sim_objects(), "room": "kitchen"}, {"embodiment": "go2"}) == {"embodiment": "go2", "object_list": d}
    assert sim_extras({}, None) == {}


def _record(objects) -> dict:
    return {"id": "s-1", "split": "train", "granularity": "step", "instruction": "Go to the sink.",
            "observation": {"rgb": {"paths": ["f.png"]}, "objects": objects},
            "output": '<think>go</think><answer>{"velocity":[0.5,0.0,0.0],"behavior":"locomotion"}</answer>',
            "action": {"velocity": [0.5, 0.0, 0.0], "behavior": "locomotion"}}


def test_a_stored_object_list_is_validated_field_by_field(tmp_path):
    good = object_list(_sim_objects(), None)
    assert check_object_list(good) == []
    bad = {"in_view": [{"category": "sink", "color": 3, "bearing_deg": float("nan"), "distance_m": True}], "extra": 1}
    fields = [f for f, _ in check_object_list(bad)]
    assert fields == ["observation.objects", "observation.objects.in_view[0].color", "observation.objects.in_view[0].bearing_deg",
                      "observation.objects.in_view[0].distance_m"]
    p = tmp_path / "d.jsonl"
    p.write_text(json.dumps(_record(good)) + "\n" + json.dumps(_record({"in_view": "sink"})) + "\n")
    problems = validate_file(p)
    assert [(x.line, x.field) for x in problems if not x.warning] == [(2, "observation.objects.in_view")]
    only = dict(_record(good), observation={"objects": good})
    p.write_text(json.dumps(only) + "\n")
    assert [x.field for x in validate_file(p) if not x.warning] == ["observation"]


@pytest.fixture(scope="module")
def policies():
    corpus = ["<think>the sink is ahead</think><answer>move forward</answer>"] * 5
    return {p: MobileVLAPolicy.build(load_config("tiny", overrides=[*SMALL, f"model.perception={p}"]), corpus=corpus)
            for p in ("sensors", "object_list")}


def _obs(extras):
    rng = np.random.default_rng(0)
    return Observation(rgb=rng.integers(0, 255, (1, 32, 32, 3), dtype=np.uint8), extras=extras)


def test_the_processor_writes_the_list_instead_of_the_images(policies):
    objs = object_list(_sim_objects(), "kitchen")
    plain = policies["sensors"].processor
    ex = plain.encode(_obs({"object_list": objs}), "Go to the sink.")
    assert ex["rgb"].any() and "Seen:" not in policies["sensors"].tokenizer.decode(ex["input_ids"])

    proc, tok = policies["object_list"].processor, policies["object_list"].tokenizer
    ex = proc.encode(_obs({"object_list": objs}), "Go to the sink.")
    assert not ex["rgb"].any()
    text = tok.decode(ex["input_ids"])
    assert text.index("Mode: step") < text.index("Seen: in the kitchen") < text.index("Instruction:")
    other = proc.encode(_obs({"object_list": object_list(_sim_objects()[:1], "kitchen")}), "Go to the sink.")
    assert not torch.equal(ex["input_ids"], other["input_ids"])  # the list is what it reads
    with pytest.raises(ValueError, match="needs the simulator's object list"):
        proc.encode(_obs({}), "Go to the sink.")


def test_a_record_feeds_the_same_list(policies, tmp_path):
    import imageio.v3 as iio

    iio.imwrite(tmp_path / "f.png", np.full((32, 32, 3), 200, np.uint8))
    objs = object_list(_sim_objects(), "kitchen")
    proc = policies["object_list"].processor
    from_record = proc.encode_record(CoTRecord.from_dict(_record(objs)), root=tmp_path, with_target=False)
    live = proc.encode(_obs({"object_list": objs}), "Go to the sink.")
    assert torch.equal(from_record["input_ids"], live["input_ids"])
    with pytest.raises(ValueError, match="observation.objects"):
        rec = _record(objs)
        del rec["observation"]["objects"]
        proc.encode_record(CoTRecord.from_dict(rec), root=tmp_path, with_target=False)


def test_a_robot_server_refuses_an_object_list_checkpoint(policies, tmp_path):
    from mobilevla.deploy.backends import MobileVLABackend

    path = policies["object_list"].save_pretrained(tmp_path / "ck")
    with pytest.raises(ValueError, match="no robot provides"):
        MobileVLABackend.from_checkpoint(str(path))


def test_an_unknown_perception_is_refused():
    from mobilevla.experiments.presets import PRESETS, override_experiment

    with pytest.raises(SystemExit, match=r"perception must be one of \['sensors', 'object_list'\], got 'pixels'"):
        override_experiment(PRESETS["smoke"], ["perception=pixels"])
    with pytest.raises(ValueError, match="model.perception must be one of"):
        MobileVLAPolicy.build(load_config("tiny", overrides=[*SMALL, "model.perception=pixels"]), corpus=["x"])
