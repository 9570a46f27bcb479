"""The authors' JSONL schema: their example records validate unchanged, and every malformation
is reported at the right line and field while the valid lines around it are not. What the
authors' reader refuses is an error; our stricter checks are warnings unless ``strict``
(the rule-by-rule comparison with their reader: test_schema_authors_parity.py)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mobilevla.schema import validate_file

STEP = {
    "id": "step-0001",
    "split": "train",
    "granularity": "step",
    "instruction": "Approach the chair slowly.",
    "observation": {"rgb": {"features": "features/rgb.npy"}, "depth": {"features": "features/depth.npy"}},
    "output": '<think>The chair is ahead. Approach slowly while keeping the path clear.</think>'
    '<answer>{"velocity":[0.2,0.0,0.0],"behavior":"locomotion"}</answer>',
    "action": {"velocity": [0.2, 0.0, 0.0], "behavior": "locomotion"},
}
EPISODE = {
    "id": "episode-0001",
    "split": "train",
    "granularity": "episode",
    "instruction": "Walk past the sofa and stop at the kitchen door.",
    "history": [{"step": 0, "action": "move forward"}],
    "observation": {"rgb": {"paths": ["frames/0000.png", "frames/0001.png"]}},
    "output": "<think>The sofa is on the left; the kitchen door is straight ahead.</think>"
    "<answer>Walked past the sofa and stopped at the kitchen door.</answer>",
}
NAV = {
    "id": "nav-0001",
    "split": "train",
    "granularity": "nav",
    "instruction": "Go down the hallway.",
    "observation": {"rgb": {"features": "features/rgb.npy"}, "point": {"features": "features/point.npy"}},
    "output": "<think>The hallway continues straight ahead.</think><answer>Move forward.</answer>",
}


def _write(tmp_path: Path, lines: list[str], name: str = "data.jsonl") -> Path:
    p = tmp_path / name
    p.write_text("\n".join(lines) + "\n", encoding="utf-8")
    return p


def _mut(base: dict, fn) -> str:
    d = json.loads(json.dumps(base))
    fn(d)
    return json.dumps(d)


def test_authors_examples_validate_unchanged(tmp_path):
    p = _write(tmp_path, [json.dumps(EPISODE), json.dumps(NAV), json.dumps(STEP)])
    assert list(validate_file(p)) == []
    # Also per stage.
    assert list(validate_file(_write(tmp_path, [json.dumps(EPISODE), json.dumps(NAV)], "l.jsonl"), stage="long_sft")) == []
    assert list(validate_file(_write(tmp_path, [json.dumps(STEP)], "s.jsonl"), stage="action_sft")) == []
    assert list(validate_file(_write(tmp_path, [json.dumps(STEP)], "g.jsonl"), stage="grpo")) == []


def _set(path, value):
    def fn(d):
        node = d
        for k in path[:-1]:
            node = node[k]
        node[path[-1]] = value

    return fn


def _del(path):
    def fn(d):
        node = d
        for k in path[:-1]:
            node = node[k]
        del node[path[-1]]

    return fn


# (name, raw line, expected field, a word the message must contain)
MALFORMED = [
    ("bad json", '{"id": "x", "split": ', "json", "invalid JSON"),
    ("not an object", "[1, 2, 3]", "record", "object"),
    ("NaN literal", json.dumps(STEP).replace("\"velocity\": [0.2,", "\"velocity\": [NaN,"), "json", "NaN"),
    ("missing split", _mut(STEP, _del(["split"])), "split", "missing"),
    ("bad split", _mut(STEP, _set(["split"], "dev")), "split", "one of"),
    ("missing granularity", _mut(STEP, _del(["granularity"])), "granularity", "missing"),
    ("bad granularity", _mut(STEP, _set(["granularity"], "trajectory")), "granularity", "one of"),
    ("empty instruction", _mut(STEP, _set(["instruction"], "")), "instruction", "non-empty"),
    ("instruction not string", _mut(STEP, _set(["instruction"], ["go"])), "instruction", "string"),
    ("missing observation", _mut(STEP, _del(["observation"])), "observation", "missing"),
    ("observation not object", _mut(STEP, _set(["observation"], "rgb.npy")), "observation", "object"),
    ("empty observation", _mut(STEP, _set(["observation"], {})), "observation", "at least one"),
    ("unknown modality", _mut(STEP, _set(["observation", "lidar"], {"features": "l.npy"})), "observation.lidar", "unknown modality"),
    ("both representations", _mut(STEP, _set(["observation", "rgb"], {"features": "a.npy", "paths": ["a.png"]})), "observation.rgb", "exactly one"),
    ("no representation", _mut(STEP, _set(["observation", "depth"], {})), "observation.depth", "exactly one"),
    ("features not string", _mut(STEP, _set(["observation", "rgb"], {"features": 3})), "observation.rgb.features", "path string"),
    ("paths empty", _mut(EPISODE, _set(["observation", "rgb"], {"paths": []})), "observation.rgb.paths", "non-empty list"),
    ("path item not string", _mut(EPISODE, _set(["observation", "rgb"], {"paths": ["a.png", None]})), "observation.rgb.paths[1]", "path string"),
    ("output not string", _mut(STEP, _set(["output"], {"think": "x"})), "output", "string"),
    ("missing think tag", _mut(STEP, _set(["output"], "no tags<answer>a</answer>")), "output", "<think>"),
    ("duplicate answer tag", _mut(NAV, _set(["output"], "<think>a</think><answer>b</answer><answer>c</answer>")), "output", "exactly once"),
    ("empty think", _mut(NAV, _set(["output"], "<think>  </think><answer>b</answer>")), "output", "empty <think>"),
    ("empty answer", _mut(NAV, _set(["output"], "<think>a</think><answer></answer>")), "output", "empty <answer>"),
    ("tags out of order", _mut(NAV, _set(["output"], "<answer>b</answer><think>a</think>")), "output", "order"),
    ("text outside tags", _mut(NAV, _set(["output"], "Sure! <think>a</think><answer>b</answer>")), "output", "outside"),
    ("step with null action", _mut(STEP, _set(["action"], None)), "action", "null"),
    ("action not object", _mut(STEP, _set(["action"], [0.2, 0, 0])), "action", "object"),
    ("velocity missing", _mut(STEP, _del(["action", "velocity"])), "action.velocity", "missing"),
    ("velocity wrong length", _mut(STEP, _set(["action", "velocity"], [0.2, 0.0])), "action.velocity", "3 numbers"),
    ("velocity not list", _mut(STEP, _set(["action", "velocity"], "0.2 0 0")), "action.velocity", "list"),
    ("velocity bool", _mut(STEP, _set(["action", "velocity"], [True, 0.0, 0.0])), "action.velocity[0]", "bool"),
    ("velocity string", _mut(STEP, _set(["action", "velocity"], [0.2, "0", 0.0])), "action.velocity[1]", "string"),
    ("velocity huge -> inf", json.dumps(STEP).replace('"velocity": [0.2, 0.0, 0.0]', '"velocity": [0.2, 0.0, 1e999]'), "action.velocity[2]", "finite"),
    ("behavior missing", _mut(STEP, _del(["action", "behavior"])), "action.behavior", "missing"),
    ("behavior unknown", _mut(STEP, _set(["action", "behavior"], "fly")), "action.behavior", "vocabulary"),
    ("behavior not string", _mut(STEP, _set(["action", "behavior"], 1)), "action.behavior", "string"),
]


# Our checks beyond the authors' reader: reported as warnings, errors only with strict.
WARNED = [
    ("missing id", _mut(STEP, _del(["id"])), "id", "missing"),
    ("id not string", _mut(STEP, _set(["id"], 7)), "id", "string"),
    ("empty id", _mut(STEP, _set(["id"], "  ")), "id", "non-empty"),
    ("embodiment unknown", _mut(STEP, _set(["embodiment"], "spot")), "embodiment", "one of"),
    ("nav_action bad grammar", _mut(NAV, _set(["nav_action"], "walk ahead a bit")), "nav_action", "not a navigation command"),
    ("step_index negative", _mut(STEP, _set(["step_index"], -1)), "step_index", "non-negative"),
    ("provenance not object", _mut(STEP, _set(["provenance"], "gemini")), "provenance", "object"),
    ("NaN literal in history", json.dumps(EPISODE).replace('"step": 0', '"step": NaN'), "json", "NaN"),
]
# The authors' stage rules: fine without a stage, an error with it.
STAGE_ONLY = [
    ("missing output", _mut(STEP, _del(["output"])), "action_sft", "output", "missing"),
    ("step without action", _mut(STEP, _del(["action"])), "action_sft", "action", "explicit action"),
    ("grpo step without action", _mut(STEP, _del(["action"])), "grpo", "action", "explicit action"),
    ("episode without output", _mut(EPISODE, _del(["output"])), "long_sft", "output", "missing"),
]


def test_at_least_30_distinct_malformations():
    assert len({name for name, *_ in MALFORMED}) >= 30


@pytest.mark.parametrize("name,line,field,word", WARNED, ids=[m[0] for m in WARNED])
def test_stricter_checks_are_warnings_unless_strict(tmp_path, name, line, field, word):
    p = _write(tmp_path, [json.dumps(EPISODE), line])
    problems = list(validate_file(p))
    assert problems and all(pr.warning and pr.line == 2 for pr in problems), [str(x) for x in problems]
    assert any(pr.field == field and word.lower() in pr.message.lower() for pr in problems), [str(x) for x in problems]
    assert all(f"{p}:2: {pr.field}: warning: " in str(pr) for pr in problems)
    strict = list(validate_file(p, strict=True))
    assert [(pr.field, pr.message) for pr in strict] == [(pr.field, pr.message) for pr in problems]
    assert not any(pr.warning for pr in strict)


@pytest.mark.parametrize("name,line,stage,field,word", STAGE_ONLY, ids=[m[0] for m in STAGE_ONLY])
def test_stage_requirements(tmp_path, name, line, stage, field, word):
    p = _write(tmp_path, [line])
    assert [pr for pr in validate_file(p) if not pr.warning] == []
    errors = [pr for pr in validate_file(p, stage=stage) if not pr.warning]
    assert [(pr.line, pr.field) for pr in errors] == [(1, field)] and word in errors[0].message


@pytest.mark.parametrize("name,line,field,word", MALFORMED, ids=[m[0] for m in MALFORMED])
def test_malformation_reported_at_its_line_and_field(tmp_path, name, line, field, word):
    # Valid lines before and after: only the malformed line (line 3) may be reported.
    ok1 = json.dumps(EPISODE)
    ok2 = json.dumps(NAV)
    ok3 = json.dumps({**STEP, "id": "step-0002"})
    p = _write(tmp_path, [ok1, ok2, line, ok3])
    problems = list(validate_file(p))
    assert problems, f"{name}: nothing reported"
    assert {pr.line for pr in problems} == {3}, [str(x) for x in problems]
    assert any(pr.field == field and word.lower() in pr.message.lower() for pr in problems), [str(x) for x in problems]
    assert all(str(pr).startswith(f"{p}:3: ") for pr in problems)


def test_all_malformations_in_one_file_each_reported_once(tmp_path):
    lines, expect = [], {}
    for i, (name, line, field, _) in enumerate(MALFORMED):
        lines.append(json.dumps({**STEP, "id": f"ok-{i}"}))
        lines.append(line)
        expect[2 * i + 2] = field
    # ids inside malformed lines may collide with STEP's id; give them unique ids where possible
    p = _write(tmp_path, lines)
    problems = list(validate_file(p))
    by_line: dict[int, set[str]] = {}
    for pr in problems:
        by_line.setdefault(pr.line, set()).add(pr.field)
    assert set(by_line) <= set(expect), "a valid line was reported"
    for ln, field in expect.items():
        assert field in by_line.get(ln, set()), (ln, field, by_line.get(ln))


def test_duplicate_ids_reported_on_second_occurrence(tmp_path):
    p = _write(tmp_path, [json.dumps(STEP), json.dumps(NAV), json.dumps(STEP)])
    problems = list(validate_file(p))
    assert [(pr.line, pr.field) for pr in problems] == [(3, "id")]
    assert "first on line 1" in problems[0].message and problems[0].warning  # the authors' reader never reads ids
    assert not list(validate_file(p, strict=True))[0].warning


def test_training_stages_take_train_split_and_their_granularities(tmp_path):
    val_step = {**STEP, "id": "s-val", "split": "val"}
    p = _write(tmp_path, [json.dumps(STEP), json.dumps(val_step), json.dumps(NAV)])
    problems = list(validate_file(p, stage="action_sft"))
    got = {(pr.line, pr.field) for pr in problems}
    assert got == {(2, "split"), (3, "granularity")}
    # Without a stage, a val record is fine.
    assert list(validate_file(p)) == []
    # long_sft refuses step records.
    assert {(pr.line, pr.field) for pr in validate_file(p, stage="long_sft")} == {(1, "granularity"), (2, "split"), (2, "granularity")}


def test_grpo_stage_needs_parsable_step_answer(tmp_path):
    bad = _mut({**STEP, "id": "s2"}, _set(["output"], "<think>go</think><answer>forward please</answer>"))
    p = _write(tmp_path, [json.dumps(STEP), bad])
    problems = list(validate_file(p, stage="grpo"))
    assert [(pr.line, pr.field, pr.warning) for pr in problems] == [(2, "output", True)]


def test_nav_answers_are_free_text_in_validation(tmp_path):
    # The authors' nav example answers "Move forward." -- validation accepts free text.
    rec = _mut(NAV, _set(["output"], "<think>Hall ahead.</think><answer>Keep going until the door, then left.</answer>"))
    assert list(validate_file(_write(tmp_path, [rec]))) == []


def test_check_files_loads_and_checks_shapes(tmp_path):
    feat = tmp_path / "features"
    feat.mkdir()
    np.save(feat / "rgb.npy", np.zeros((4, 16), np.float32))  # [tokens, C]
    np.save(feat / "depth.npy", np.zeros((2, 4, 16), np.float32))  # [frames, tokens, C]
    np.save(feat / "point.npy", np.zeros((16,), np.float32))  # wrong: 1-D
    bad = np.zeros((4, 16), np.float32)
    bad[0, 0] = np.nan
    np.save(feat / "nan.npy", bad)
    (tmp_path / "frames").mkdir()
    from PIL import Image

    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(tmp_path / "frames" / "0000.png")
    np.save(tmp_path / "frames" / "d.npy", np.ones((8, 8), np.float32))
    ep = _mut(EPISODE, _set(["observation"], {"rgb": {"paths": ["frames/0000.png", "frames/missing.png"]}, "depth": {"paths": ["frames/d.npy"]}}))
    nan = _mut({**STEP, "id": "s-nan"}, _set(["observation"], {"rgb": {"features": "features/nan.npy"}}))
    p = _write(tmp_path, [json.dumps(STEP), json.dumps(NAV), ep, nan])
    problems = list(validate_file(p, check_files=True))
    got = {(pr.line, pr.field) for pr in problems}
    assert got == {
        (2, "observation.point.features"),  # 1-D features
        (3, "observation.rgb.paths[1]"),  # missing file
        (4, "observation.rgb.features"),  # NaN
    }, [str(x) for x in problems]
    # Without --check-files, the files are not opened.
    assert list(validate_file(p)) == []
    # --root changes where relative paths resolve: everything is missing from an empty root.
    empty = tmp_path / "elsewhere"
    empty.mkdir()
    missing = [pr for pr in validate_file(p, check_files=True, root=empty)]
    assert all("not found" in pr.message for pr in missing) and len(missing) >= 6


def test_pickled_npy_is_refused(tmp_path):
    (tmp_path / "features").mkdir()
    np.save(tmp_path / "features" / "rgb.npy", np.array([{"a": 1}], dtype=object), allow_pickle=True)
    rec = _mut(STEP, _set(["observation"], {"rgb": {"features": "features/rgb.npy"}}))
    problems = list(validate_file(_write(tmp_path, [rec]), check_files=True))
    assert [pr.field for pr in problems] == ["observation.rgb.features"]
    assert "cannot load" in problems[0].message


def test_cli_exit_codes_and_output(tmp_path):
    good = _write(tmp_path, [json.dumps(EPISODE), json.dumps(NAV), json.dumps(STEP)], "good.jsonl")
    bad = _write(tmp_path, [json.dumps(STEP), _mut(STEP, _set(["action", "behavior"], "fly"))], "bad.jsonl")
    r = subprocess.run([sys.executable, "-m", "mobilevla.cli", "data", "validate", str(good)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout == ""
    r = subprocess.run([sys.executable, "-m", "mobilevla.cli", "data", "validate", str(bad), "--stage", "action_sft"], capture_output=True, text=True)
    assert r.returncode == 1
    lines = r.stdout.strip().splitlines()
    assert lines[0].startswith(f"{bad}:2: action.behavior: ")
    # id duplicated too (both lines use STEP's id): a warning
    assert any(l.startswith(f"{bad}:2: id: warning: duplicate") for l in lines)
    dup = _write(tmp_path, [json.dumps(STEP), json.dumps(STEP)], "dup.jsonl")
    r = subprocess.run([sys.executable, "-m", "mobilevla.cli", "data", "validate", str(dup)], capture_output=True, text=True)
    assert r.returncode == 0 and "warning: duplicate" in r.stdout and "1 warning" in r.stderr
    r = subprocess.run([sys.executable, "-m", "mobilevla.cli", "data", "validate", str(dup), "--strict"], capture_output=True, text=True)
    assert r.returncode == 1 and r.stdout.startswith(f"{dup}:2: id: duplicate")
    r = subprocess.run([sys.executable, "-m", "mobilevla.cli", "data", "validate", str(tmp_path / "nope.jsonl")], capture_output=True, text=True)
    assert r.returncode == 1 and "file not found" in r.stdout


def test_large_file_streams_in_constant_memory(tmp_path):
    # 60K lines (~20 MB): the validator must not hold the file; peak RSS growth stays small.
    p = tmp_path / "big.jsonl"
    with open(p, "w") as fh:
        for i in range(60_000):
            fh.write(json.dumps({**STEP, "id": f"s{i}", "instruction": "x" * 200}) + "\n")
    code = (
        "import resource,sys;from mobilevla.schema import validate_file;"
        "base=resource.getrusage(resource.RUSAGE_SELF).ru_maxrss;"
        f"n=sum(1 for _ in validate_file({str(p)!r}));"
        "print(n, resource.getrusage(resource.RUSAGE_SELF).ru_maxrss-base)"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    n, grew_kb = map(int, r.stdout.split())
    assert n == 0
    assert p.stat().st_size > 15e6
    assert grew_kb < 12_000, f"RSS grew by {grew_kb} KB while streaming a {p.stat().st_size/1e6:.0f} MB file"
