"""The engine end to end: granularities, split refusal, provenance, crash-and-resume, the CLI."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mobilevla.data.config import DataConfig
from mobilevla.data.engine import JOURNAL, ResumeMismatch, generate, load_sources
from mobilevla.data.requests import SplitError
from mobilevla.data.synthetic import write_corridor_trajectory
from mobilevla.schema import parse_nav_answer, parse_output, parse_step_answer, validate_file
from mobilevla.types import NavCommand


def _trajs(root: Path, n: int, split: str = "train") -> Path:
    for k in range(n):
        write_corridor_trajectory(root / f"ep{k}", f"ep{k}", split=split, seed=k, forward_steps=6 + k % 3)
    return root


def _cli(*args: str, **kw) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mobilevla.cli", "data", *args], capture_output=True, text=True, timeout=120, **kw)


def test_three_granularities_mix_and_valid_output(tmp_path):
    src = _trajs(tmp_path / "t", 4)
    res = generate(load_sources([src]), tmp_path / "out", DataConfig(), progress=False)
    recs = [json.loads(l) for l in res.dataset.read_text().splitlines()]
    by = {g: [r for r in recs if r["granularity"] == g] for g in ("episode", "step", "nav")}
    assert len(by["episode"]) == 4 and len(by["step"]) == 17 and len(by["nav"]) == 8  # 18:78:38 scaled to 4 episodes
    for r in by["step"]:
        act = parse_step_answer(parse_output(r["output"])[1])
        assert list(act.velocity) == r["action"]["velocity"] and r["step_index"] is not None
        assert r["observation"]["rgb"]["paths"][-1].endswith(f"rgb/{r['step_index']:04d}.png")
        assert r["history"] is None or len(r["history"]) <= 4
    for r in by["nav"]:
        cmd = parse_nav_answer(parse_output(r["output"])[1])
        assert cmd.text() == r["nav_action"]
    for r in by["episode"]:
        plan = parse_output(r["output"])[1].split("; ")
        assert plan[-1] == "stop" and all(NavCommand.parse(p) for p in plan)
        assert len(r["observation"]["rgb"]["paths"]) == 6
        assert "succeeded" in r["output"] or "success" in r["output"]
    for r in recs:  # provenance of every record
        p = r["provenance"]
        assert p["source_split"] == "train" and p["teacher"] == "template" and p["prompt_version"] == "v1"
        assert Path(p["trajectory"]).name == f"ep{r['episode_id'][2:]}"
        for mod in r["observation"].values():
            for rel in mod["paths"]:
                assert (tmp_path / "out" / rel).is_file()  # self-contained
    assert list(validate_file(res.dataset, check_files=True)) == []
    assert _cli("validate", str(res.dataset), "--check-files", "--stage", "long_sft").returncode == 1  # step records in it
    assert _cli("validate", str(res.dataset), "--check-files").returncode == 0
    stats = json.loads((tmp_path / "out" / "stats.json").read_text())
    assert stats["final"]["total"] == len(recs) == stats["rows"][-1]["retained"]


def test_template_teacher_is_deterministic_and_varied(tmp_path):
    src = _trajs(tmp_path / "t", 3)
    a = generate(load_sources([src]), tmp_path / "a", DataConfig(), progress=False).dataset.read_bytes()
    b = generate(load_sources([src]), tmp_path / "b", DataConfig(), progress=False).dataset.read_bytes()
    assert a == b
    openings = {parse_output(json.loads(l)["output"])[0].split(".")[0] for l in a.decode().splitlines()}
    assert len(openings) >= 3  # varied phrasing


@pytest.mark.parametrize("split", ["val_seen", "val_unseen", "test", "val"])
def test_refuses_non_train_splits(tmp_path, split):
    _trajs(tmp_path / "t", 2)
    write_corridor_trajectory(tmp_path / "t" / "bad", "bad", split=split)
    with pytest.raises(SplitError, match=split):
        generate(load_sources([tmp_path / "t"]), tmp_path / "out", DataConfig(), progress=False)
    assert not (tmp_path / "out" / JOURNAL).exists()  # nothing was annotated
    r = _cli("generate", "--trajectories", str(tmp_path / "t"), "--out", str(tmp_path / "out2"), "--no-progress")
    assert r.returncode == 2 and "train" in r.stderr and "bad" in r.stderr
    assert not (tmp_path / "out2" / JOURNAL).exists()


def test_resume_refuses_a_changed_configuration(tmp_path):
    src = load_sources([_trajs(tmp_path / "t", 2)])
    generate(src, tmp_path / "out", DataConfig(), progress=False)
    with pytest.raises(ResumeMismatch, match="mix"):
        generate(src, tmp_path / "out", DataConfig(mix={"episode": 1.0, "step": 1.0, "nav": 1.0}), progress=False)


def _lines(p: Path) -> int:
    try:
        return p.read_bytes().count(b"\n")
    except FileNotFoundError:
        return 0


def test_kill_and_resume_loses_and_duplicates_nothing(tmp_path):
    src = _trajs(tmp_path / "t", 12)
    ref = generate(load_sources([src]), tmp_path / "ref", DataConfig(), progress=False)
    expected = ref.dataset.read_bytes()
    out = tmp_path / "killed"
    journal = out / JOURNAL
    cmd = [sys.executable, "-m", "mobilevla.cli", "data", "generate", "--trajectories", str(src), "--out", str(out),
           "--no-progress", "--rate-limit", "60"]
    for kill_at in (0.2, 0.55):  # kill twice, at different points
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        deadline = time.monotonic() + 600  # a loaded machine may take minutes to start the child
        while _lines(journal) < kill_at * ref.planned and time.monotonic() < deadline:
            time.sleep(0.01)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait()
        assert 0 < _lines(journal) < ref.planned, "the kill must land mid-run"
        assert not (out / "mobilevla_cot.jsonl").exists()
    r = subprocess.run(cmd[:-2], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    got = (out / "mobilevla_cot.jsonl").read_bytes()
    ids = [json.loads(l)["id"] for l in got.decode().splitlines()]
    assert len(ids) == len(set(ids))
    assert got.replace(str(out).encode(), b"") == expected.replace(str(tmp_path / "ref").encode(), b"")
    jids = [json.loads(l)["id"] for l in journal.read_text().splitlines()]
    assert len(jids) == len(set(jids)) == ref.planned  # nothing generated twice
    assert "reused" in r.stderr


def test_torn_journal_line_is_repaired(tmp_path):
    src = load_sources([_trajs(tmp_path / "t", 2)])
    res = generate(src, tmp_path / "out", DataConfig(), progress=False)
    expected = res.dataset.read_bytes()
    j = tmp_path / "out" / JOURNAL
    lines = j.read_text().splitlines(keepends=True)
    j.write_text("".join(lines[:-2]) + lines[-2][: len(lines[-2]) // 2])  # a kill in the middle of a write
    res2 = generate(src, tmp_path / "out", DataConfig(), progress=False)
    assert res2.requested == 2 and res2.dataset.read_bytes() == expected
    assert len(j.read_text().splitlines()) == len(lines)


def test_step_facts_observable_withholds_what_only_the_simulator_knows(tmp_path):
    from mobilevla.data.requests import PRIVILEGED_STEP_FACTS, plan_requests

    src = load_sources([_trajs(tmp_path / "t", 2)])
    mix = {"episode": 1.0, "step": 1.0, "nav": 1.0}
    obs = [r for r in plan_requests(src, DataConfig(mix=mix)) if r.granularity in ("step", "nav")]
    priv = [r for r in plan_requests(src, DataConfig(mix=mix, step_facts="privileged")) if r.granularity in ("step", "nav")]
    assert obs and len(obs) == len(priv)
    assert all(k not in r.facts for r in obs for k in PRIVILEGED_STEP_FACTS)
    assert all("objects" in r.facts and "obstacle_ahead_m" in r.facts for r in obs)
    assert all(k in r.facts for r in priv for k in ("progress", "distance_to_goal_m"))
    out_o = generate(src, tmp_path / "o", DataConfig(mix=mix), progress=False).dataset.read_text()
    out_p = generate(src, tmp_path / "p", DataConfig(mix=mix, step_facts="privileged"), progress=False).dataset.read_text()
    steps_o = [json.loads(l)["output"] for l in out_o.splitlines() if '"granularity":"step"' in l]
    steps_p = [json.loads(l)["output"] for l in out_p.splitlines() if '"granularity":"step"' in l]
    assert not any("m away" in t or "% of" in t for t in steps_o)
    assert all("m away" in t for t in steps_p)
    with pytest.raises(ValueError, match="step_facts"):
        DataConfig(step_facts="oracle")


def test_template_teacher_says_whether_the_goal_object_is_in_view():
    import random

    from mobilevla.data.template_teacher import _goal_in_view

    stool = {"category": "stool", "color": "green", "bearing_deg": 2, "distance_m": 1.1}
    chair = {"category": "chair", "color": "red", "bearing_deg": 50, "distance_m": 2.0}
    f = {"goal": "the green stool in the office", "objects": [chair, stool]}
    s = _goal_in_view(random.Random(0), [], f)
    assert "green stool" in s and "1.1 m straight ahead" in s
    f = {"goal": "the green stool in the office", "objects": [chair]}
    assert "not" in _goal_in_view(random.Random(0), [], f) or "cannot" in _goal_in_view(random.Random(0), [], f)
    # no goal description: the instruction's last named landmark
    assert "red chair, is 2 m on my left" in _goal_in_view(random.Random(1), ["sofa", "chair"], {"objects": [chair]}) \
        or "red chair, 2 m on my left" in _goal_in_view(random.Random(1), ["sofa", "chair"], {"objects": [chair]})
    assert _goal_in_view(random.Random(0), [], {"objects": [chair]}) == ""


def test_goal_check_layout_names_the_goal_lists_it_then_claims_it():
    from types import SimpleNamespace

    from mobilevla.data.template_teacher import GOAL_CHECK_VERSION, TEMPLATE_VERSION, TemplateTeacher

    near = [{"category": c, "color": "black", "bearing_deg": 0, "distance_m": d} for c, d in (("table", 0.9), ("tv", 1.0), ("lamp", 1.2))]
    goal = {"category": "chair", "color": "beige", "bearing_deg": 40, "distance_m": 2.5}
    other = {"category": "chair", "color": "black", "bearing_deg": 0, "distance_m": 1.1}
    action = {"vx": 0.8, "vy": 0.0, "omega": 0.5, "behavior": "locomotion"}

    def request(objects):
        facts = {"goal": "the beige chair in the living_room", "room": "living_room", "objects": objects,
                 "obstacle_ahead_m": 2.0, "action": action}
        return SimpleNamespace(id="ep-step-0003", granularity="step", facts=facts, targets=["sofa", "chair"],
                               instruction="Turn left at the gray sofa. Stop next to the beige chair.",
                               expert_answer='{"velocity":[0.8,0.0,0.5],"behavior":"locomotion"}')

    assert TemplateTeacher().version == TEMPLATE_VERSION and TemplateTeacher(goal_check=True).version == GOAL_CHECK_VERSION
    # the goal is the fifth-nearest object in view: it is still listed, and the claim comes after the list
    text = TemplateTeacher(goal_check=True).annotate(request([*near, other, goal])).text
    assert "beige chair by way of the sofa" in text
    listed, claim = text.index("the beige chair 2.5 m"), text.index("The goal is in")
    assert listed < claim and "the goal is in view: the beige chair" in text.lower().replace("in sight", "in view")
    # a chair of another colour is listed but is not the goal
    text = TemplateTeacher(goal_check=True).annotate(request([*near[:2], other])).text
    assert "black chair 1.1 m" in text and ("The goal is not in view" in text or "The goal is not in sight" in text)
    # the default layout is unchanged: the claim first, the goal by its category
    text = TemplateTeacher().annotate(request([*near, other, goal])).text
    assert "to the chair by way" in text or "for the chair by way" in text or "is the chair by way" in text
    assert text.index("The goal is in") < text.index("the black table")


def test_claim_range_claims_the_goal_only_that_close_and_names_itself_in_the_version():
    from types import SimpleNamespace

    from mobilevla.data.config import TeacherConfig
    from mobilevla.data.teachers import build_teacher
    from mobilevla.data.template_teacher import TEMPLATE_VERSION, TemplateTeacher

    goal = {"category": "chair", "color": "beige", "bearing_deg": 40, "distance_m": 4.5}
    facts = {"goal": "the beige chair in the living_room", "room": "living_room", "objects": [goal],
             "obstacle_ahead_m": 2.0, "action": {"vx": 0.8, "vy": 0.0, "omega": 0.5, "behavior": "locomotion"}}
    req = SimpleNamespace(id="ep-step-0003", granularity="step", facts=facts, targets=["chair"], instruction="Stop next to the beige chair.",
                          expert_answer='{"velocity":[0.8,0.0,0.5],"behavior":"locomotion"}')
    teacher = build_teacher(TeacherConfig(goal_claim_range_m=3.0))
    assert teacher.version == TEMPLATE_VERSION + "-claim3m" and TemplateTeacher().version == TEMPLATE_VERSION
    far = teacher.annotate(req).text
    assert ("The goal is not close yet: the beige chair is 4.5 m on my left." in far
            or "The goal is not near yet: the beige chair is 4.5 m on my left." in far), far
    assert "The goal is in" in TemplateTeacher().annotate(req).text  # without a range: in view at 4.5 m
    goal["distance_m"] = 2.5
    assert "The goal is in view: the beige chair, 2.5 m on my left." in teacher.annotate(req).text.replace("in sight", "in view")
    for bad in (0, -1.0, "3"):
        with pytest.raises(ValueError, match="teacher.goal_claim_range_m must be a distance > 0"):
            TeacherConfig(goal_claim_range_m=bad)
        with pytest.raises(ValueError, match="goal_claim_range_m must be a distance > 0"):
            TemplateTeacher(goal_claim_range_m=bad)


def test_perturbed_steps_are_history_but_never_targets(tmp_path):
    """A DART-perturbed step (``StepLabel.perturbed``) gets no step or nav sample, ends a merged
    nav run, and still appears in the history of the steps after it."""
    from mobilevla.data.requests import nav_segments, plan_requests
    from mobilevla.trajectory import Trajectory

    d = _trajs(tmp_path / "t", 1) / "ep0"
    t = Trajectory.load(d)
    forward = [i for i, s in enumerate(t.steps) if s.nav_action and s.nav_action.startswith("move forward")]
    k = forward[2]
    t.steps[k].perturbed = True
    t.save(d)
    src = load_sources([tmp_path / "t"])
    reqs = plan_requests(src, DataConfig(mix={"episode": 1.0, "step": 1000.0, "nav": 1000.0}))  # every candidate
    pk = t.steps[k].step_index
    assert pk not in {r.step_index for r in reqs if r.granularity in ("step", "nav")}
    after = [r for r in reqs if r.granularity == "step" and r.step_index == t.steps[k + 1].step_index]
    assert after and pk in [h["step"] for h in after[0].history]
    # the merged forward run is cut at the perturbed step
    starts = [i for i, _ in nav_segments(t, 1e9, 1e9, targets_only=True)]
    assert k not in starts and (k + 1) in starts
    assert (k + 1) not in [i for i, _ in nav_segments(t, 1e9, 1e9)]


def test_object_list_written_on_every_granularity_when_asked(tmp_path):
    from mobilevla.trajectory import Trajectory

    src = _trajs(tmp_path / "t", 3)
    plain = generate(load_sources([src]), tmp_path / "plain", DataConfig(), progress=False)
    assert all("objects" not in json.loads(l)["observation"] for l in plain.dataset.read_text().splitlines())
    res = generate(load_sources([src]), tmp_path / "out", DataConfig(object_list=True), progress=False)
    recs = [json.loads(l) for l in res.dataset.read_text().splitlines()]
    assert {r["granularity"] for r in recs} == {"episode", "step", "nav"}
    trajs = {f"ep{k}": Trajectory.load(src / f"ep{k}") for k in range(3)}
    for r in recs:
        objs = r["observation"]["objects"]
        t = trajs[r["episode_id"]]
        k = int(r["observation"]["rgb"]["paths"][-1].rsplit("/", 1)[1].split(".")[0])  # the current frame's step
        step = next(s for s in t.steps if s.step_index == k)
        assert [o["category"] for o in objs["in_view"]] == [o.category for o in sorted(step.objects_in_view, key=lambda o: o.distance_m)][:6]
        assert objs["room"] == step.room
    assert any(r["observation"]["objects"]["in_view"] for r in recs)
    assert list(validate_file(res.dataset, check_files=True)) == []
    # the same records otherwise: the list is added, nothing else changes
    strip = [dict(r, observation={m: v for m, v in r["observation"].items() if m != "objects"}) for r in recs]
    assert [json.dumps(r, sort_keys=True) for r in strip] == [json.dumps(json.loads(l), sort_keys=True)
                                                             for l in plain.dataset.read_text().splitlines()]


def test_instruction_part_layout_opens_with_the_sentence_being_carried_out(tmp_path):
    from types import SimpleNamespace

    from mobilevla.data.config import TeacherConfig
    from mobilevla.data.requests import plan_requests
    from mobilevla.data.teachers import build_teacher
    from mobilevla.data.template_teacher import PART_SUFFIX, TEMPLATE_VERSION

    teacher = build_teacher(TeacherConfig(instruction_part=True))
    assert teacher.version == TEMPLATE_VERSION + PART_SUFFIX
    facts = {"room": "office", "objects": [], "obstacle_ahead_m": 2.0, "instruction_part": "Turn left at the gray lamp.",
             "action": {"vx": 0.0, "vy": 0.0, "omega": 1.6, "behavior": "locomotion"}}
    req = SimpleNamespace(id="ep-step-0000", granularity="step", facts=facts, targets=["lamp", "chair"],
                          instruction="Turn left at the gray lamp. Stop next to the red chair.",
                          expert_answer='{"velocity":[0.0,0.0,1.6],"behavior":"locomotion"}')
    text = teacher.annotate(req).text
    assert text.startswith("<think>Now: turn left at the gray lamp. ") and text.split("</think>")[0].endswith("left on the spot.")
    facts.pop("instruction_part")
    with pytest.raises(ValueError, match="ep-step-0000: the instruction-part layout needs the fact instruction_part"):
        teacher.annotate(req)

    # the engine: the parts of each episode (DataConfig.instruction_parts) become that fact, the
    # goal's sentence at the stop; without parts for an episode the fact is absent
    src = load_sources([_trajs(tmp_path / "t", 2)])
    parts = {"ep0": [["Walk forward past the box.", 0.5], ["Stop next to the door.", 0.0]]}
    reqs = plan_requests(src, DataConfig(mix={"step": 1.0}, instruction_parts=parts))  # every step sample
    steps = {s.step_index: s for s in src[0].traj.steps}  # ep0: 2.5 m to go, down to the stop
    ep0 = [r for r in reqs if r.episode_id == "ep0"]
    want = {r.id: "Stop next to the door." if steps[r.step_index].distance_to_goal_m <= 0.5 or r.facts["action"]["behavior"] == "stop"
            else "Walk forward past the box." for r in ep0}
    assert len(set(want.values())) == 2 and {r.id: r.facts["instruction_part"] for r in ep0} == want
    assert all("instruction_part" not in r.facts for r in reqs if r.episode_id == "ep1")


def test_history_parts_name_the_sentence_each_past_step_was_carrying_out(tmp_path):
    """With DataConfig.history_parts each history entry carries the sentence its own step's
    rationale names (the fact instruction_part of that step), so the prompt shows the policy
    where on the route it was a step ago; without it the entries are as before."""
    from mobilevla.data.requests import plan_requests
    from mobilevla.history import part_phrase

    src = load_sources([_trajs(tmp_path / "t", 1)])
    parts = {"ep0": [["Walk forward past the box.", 0.5], ["Stop next to the door.", 0.0]]}
    with_parts = plan_requests(src, DataConfig(mix={"step": 1.0}, instruction_parts=parts, history_parts=True))
    plain = plan_requests(src, DataConfig(mix={"step": 1.0}, instruction_parts=parts))
    named = {r.step_index: r.facts["instruction_part"] for r in with_parts if r.id.startswith(f"{src[0].key}-step-")}
    seen = 0
    for r, q in zip(with_parts, plain):
        assert r.id == q.id
        assert [{k: v for k, v in e.items() if k != "part"} for e in r.history] == q.history
        assert all("part" not in e for e in q.history)
        for e in r.history:
            if e["step"] in named:  # a step with its own sample: the sentence its rationale names
                assert e["part"] == part_phrase(named[e["step"]])
                seen += 1
    assert seen > 0 and len({e["part"] for r in with_parts for e in r.history}) == 2
