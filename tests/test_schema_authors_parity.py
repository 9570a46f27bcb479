"""Parity with the authors' reader (``mobilevla_r1/data.py``, ``validate_record``): their three
example files, byte for byte (tests/data/authors/), validate and load for training here, and
one record on each side of every rule of their reader gets the same verdict here: accepted
(no error; our stricter checks may warn) or refused (an error naming the field)."""

import json
from pathlib import Path

import pytest

from mobilevla.schema import validate_file, validate_record
from mobilevla.train.data import load_stage_records
from mobilevla.types import BehaviorVocab

AUTHORS = Path(__file__).parent / "data" / "authors"
VOCAB = BehaviorVocab()


def _errors(path, **kw):
    return [str(p) for p in validate_file(path, **kw) if not p.warning]


def test_the_authors_example_files_are_the_published_bytes():
    sizes = {p.name: p.stat().st_size for p in AUTHORS.glob("*.jsonl")}
    assert sizes == {"inference.jsonl": 243, "step.jsonl": 462, "episode_nav.jsonl": 757}


@pytest.mark.parametrize("name,stage", [
    ("inference.jsonl", None),  # a test-split step record with no output and no action
    ("step.jsonl", None), ("step.jsonl", "action_sft"), ("step.jsonl", "grpo"),
    ("episode_nav.jsonl", None), ("episode_nav.jsonl", "long_sft"),
])
def test_the_authors_examples_validate(name, stage):
    problems = list(validate_file(AUTHORS / name, stage=stage))
    assert problems == [], [str(p) for p in problems]


def test_the_authors_examples_load_for_their_stages():
    step = load_stage_records([AUTHORS / "step.jsonl"], "action_sft")
    assert [r.record.id for r in step] == ["step-0001"] and step[0].record.action.velocity == (0.2, 0.0, 0.0)
    assert [r.record.id for r in load_stage_records([AUTHORS / "step.jsonl"], "grpo")] == ["step-0001"]
    long = load_stage_records([AUTHORS / "episode_nav.jsonl"], "long_sft")
    assert [r.record.granularity for r in long] == ["episode", "nav"]
    # the inference file: valid, but no stage trains on a test record (their reader refuses it for a stage too)
    assert _errors(AUTHORS / "inference.jsonl", stage="action_sft") == [
        f"{AUTHORS / 'inference.jsonl'}:1: split: stage action_sft accepts train records only, got 'test'",
        f"{AUTHORS / 'inference.jsonl'}:1: output: missing (stage action_sft trains on the output)",
        f"{AUTHORS / 'inference.jsonl'}:1: action: missing (stage action_sft needs an explicit action target; "
        "text is not parsed into one)",
    ]


STEP = json.loads((AUTHORS / "step.jsonl").read_text())
EPISODE, NAV = (json.loads(line) for line in (AUTHORS / "episode_nav.jsonl").read_text().splitlines())


def _with(base, **changes):
    d = json.loads(json.dumps(base))
    for k, v in changes.items():
        if v is _DROP:
            d.pop(k, None)
        else:
            d[k] = v
    return d


_DROP = object()
OBS = STEP["observation"]

# (rule, record, stage, accepted by the authors' reader, the field our error names when refused)
RULES = [
    ("record is an object", STEP, None, True, None),
    ("record not an object", ["not", "a", "record"], None, False, "record"),
    ("instruction non-empty", _with(STEP, instruction="Go."), None, True, None),
    ("instruction whitespace", _with(STEP, instruction="  "), None, False, "instruction"),
    ("instruction missing", _with(STEP, instruction=_DROP), None, False, "instruction"),
    ("instruction not a string", _with(STEP, instruction=3), None, False, "instruction"),
    ("granularity step", STEP, None, True, None),
    ("granularity nav", NAV, None, True, None),
    ("granularity unknown", _with(STEP, granularity="trajectory"), None, False, "granularity"),
    ("long_sft takes episode", EPISODE, "long_sft", True, None),
    ("long_sft refuses step", STEP, "long_sft", False, "granularity"),
    ("action_sft takes step", STEP, "action_sft", True, None),
    ("action_sft refuses nav", NAV, "action_sft", False, "granularity"),
    ("grpo refuses episode", EPISODE, "grpo", False, "granularity"),
    ("a stage takes split train", STEP, "grpo", True, None),
    ("a stage refuses split val", _with(STEP, split="val"), "grpo", False, "split"),
    ("split test without a stage", _with(STEP, split="test"), None, True, None),
    ("split val without a stage", _with(STEP, split="val"), None, True, None),
    ("split unknown", _with(STEP, split="dev"), None, False, "split"),
    ("split missing", _with(STEP, split=_DROP), None, False, "split"),
    ("output well-formed", NAV, None, True, None),
    ("output absent without a stage", _with(NAV, output=_DROP), None, True, None),
    ("output malformed", _with(NAV, output="<think>a</think>"), None, False, "output"),
    ("output duplicate tag", _with(NAV, output="<think>a</think><answer>b</answer><answer>c</answer>"), None, False, "output"),
    ("output null", _with(NAV, output=None), None, False, "output"),
    ("long_sft needs output", _with(NAV, output=_DROP), "long_sft", False, "output"),
    ("action_sft needs output", _with(STEP, output=_DROP), "action_sft", False, "output"),
    ("grpo does not need output", _with(STEP, output=_DROP), "grpo", True, None),
    ("action valid", STEP, None, True, None),
    ("action with integer velocity", _with(STEP, action={"velocity": [0, 0, 1], "behavior": "stop"}), None, True, None),
    ("action on an episode record", _with(EPISODE, action={"velocity": [0.0, 0.0, 0.0], "behavior": "sit"}), None, True, None),
    ("action not a mapping", _with(STEP, action=[0.2, 0.0, 0.0]), None, False, "action"),
    ("action null", _with(STEP, action=None), None, False, "action"),
    ("velocity missing", _with(STEP, action={"behavior": "locomotion"}), None, False, "action.velocity"),
    ("velocity of 2", _with(STEP, action={"velocity": [0.2, 0.0], "behavior": "locomotion"}), None, False, "action.velocity"),
    ("velocity bool", _with(STEP, action={"velocity": [True, 0.0, 0.0], "behavior": "locomotion"}), None, False, "action.velocity[0]"),
    ("velocity string", _with(STEP, action={"velocity": ["0.2", 0.0, 0.0], "behavior": "locomotion"}), None, False, "action.velocity[0]"),
    ("behavior unknown", _with(STEP, action={"velocity": [0.2, 0.0, 0.0], "behavior": "fly"}), None, False, "action.behavior"),
    ("behavior missing", _with(STEP, action={"velocity": [0.2, 0.0, 0.0]}), None, False, "action.behavior"),
    ("step without action, no stage", _with(STEP, action=_DROP), None, True, None),
    ("action_sft needs action", _with(STEP, action=_DROP), "action_sft", False, "action"),
    ("grpo needs action", _with(STEP, action=_DROP), "grpo", False, "action"),
    ("long_sft does not need action", EPISODE, "long_sft", True, None),
    ("observation features", STEP, None, True, None),
    ("observation paths", _with(STEP, observation={"rgb": {"paths": ["a.png", "b.png"]}}), None, True, None),
    ("observation one modality", _with(STEP, observation={"point": OBS["point"]}), None, True, None),
    ("observation missing", _with(STEP, observation=_DROP), None, False, "observation"),
    ("observation empty", _with(STEP, observation={}), None, False, "observation"),
    ("observation not a mapping", _with(STEP, observation=["rgb"]), None, False, "observation"),
    ("modality unknown", _with(STEP, observation={**OBS, "lidar": {"features": "l.npy"}}), None, False, "observation.lidar"),
    ("modality item not a mapping", _with(STEP, observation={"rgb": "rgb.npy"}), None, False, "observation.rgb"),
    ("modality with both keys", _with(STEP, observation={"rgb": {"features": "a.npy", "paths": ["a.png"]}}), None, False, "observation.rgb"),
    ("modality with an extra key", _with(STEP, observation={"rgb": {"features": "a.npy", "dims": 3}}), None, False, "observation.rgb"),
    ("modality with neither key", _with(STEP, observation={"rgb": {}}), None, False, "observation.rgb"),
    ("paths empty", _with(STEP, observation={"rgb": {"paths": []}}), None, False, "observation.rgb.paths"),
    ("paths not a list", _with(STEP, observation={"rgb": {"paths": "a.png"}}), None, False, "observation.rgb.paths"),
    ("path blank", _with(STEP, observation={"rgb": {"paths": ["a.png", " "]}}), None, False, "observation.rgb.paths[1]"),
    ("features blank", _with(STEP, observation={"rgb": {"features": ""}}), None, False, "observation.rgb.features"),
    ("id never read: integer", _with(STEP, id=17), "action_sft", True, None),
    ("id never read: absent", _with(STEP, id=_DROP), "action_sft", True, None),
    ("history never read", _with(STEP, history={"anything": [1, "x"]}), None, True, None),
]


@pytest.mark.parametrize("rule,record,stage,accepted,field", RULES, ids=[r[0] for r in RULES])
def test_each_rule_of_the_authors_reader(tmp_path, rule, record, stage, accepted, field):
    errors = validate_record(record, vocab=VOCAB, stage=stage)
    if accepted:
        assert errors == [], errors
    else:
        assert errors and errors[0][0] == field, errors
    # the same verdict from the file validator, at its line, next to a valid line
    p = tmp_path / "d.jsonl"
    p.write_text(json.dumps(EPISODE if stage == "long_sft" else STEP) + "\n" + json.dumps(record) + "\n")
    file_errors = [pr for pr in validate_file(p, stage=stage) if not pr.warning]
    assert [pr.line for pr in file_errors] == ([] if accepted else [2] * len(file_errors))
    assert accepted or file_errors[0].field == field


def test_records_without_or_with_integer_ids_load_for_training(tmp_path):
    p = tmp_path / "ids.jsonl"
    p.write_text("\n".join(json.dumps(r) for r in (_with(STEP, id=_DROP), _with(STEP, id=17), STEP, STEP)) + "\n")
    recs = load_stage_records([p], "action_sft")
    assert [r.record.id for r in recs] == ["ids.jsonl:1", "17", "step-0001", "step-0001"]
    warned = [(pr.line, pr.field) for pr in validate_file(p)]
    assert warned == [(1, "id"), (2, "id"), (4, "id")] and all(pr.warning for pr in validate_file(p))


def test_the_trainer_applies_the_stage_rules_at_the_line(tmp_path):
    p = tmp_path / "mixed.jsonl"
    p.write_text("\n".join(json.dumps(r) for r in (STEP, _with(STEP, id="s2", output=_DROP))) + "\n")
    assert len(load_stage_records([p], "grpo")) == 2  # grpo needs no output
    with pytest.raises(ValueError, match=r"mixed.jsonl:2: output: missing \(stage action_sft"):
        load_stage_records([p], "action_sft")
    q = tmp_path / "noaction.jsonl"
    q.write_text(json.dumps(_with(STEP, action=_DROP)) + "\n")
    with pytest.raises(ValueError, match=r"noaction.jsonl:1: action: missing \(stage grpo"):
        load_stage_records([q], "grpo")
