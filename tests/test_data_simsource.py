"""The data engine on real simulator expert trajectories (``mobilevla data generate --record``)."""

from __future__ import annotations

import json
import subprocess
import sys
import time

import pytest

from mobilevla.data.config import DataConfig
from mobilevla.data.engine import load_sources
from mobilevla.data.lexicon import OBJECT_CATEGORIES, canonical
from mobilevla.data.quality import check
from mobilevla.data.requests import lexicon_for, plan_requests
from mobilevla.types import BehaviorVocab


def _cli(*args: str, timeout: float = 240) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "mobilevla.cli", "data", *args], capture_output=True, text=True, timeout=timeout)


@pytest.fixture(scope="module")
def smoke(tmp_path_factory):
    """One CLI run of the smoke preset (a few seconds on 2 cores), shared by the tests below."""
    out = tmp_path_factory.mktemp("cot") / "smoke"
    t0 = time.monotonic()
    r = _cli("generate", "--record", "smoke", "--out", str(out), "--no-progress")
    assert r.returncode == 0, r.stderr
    return out, r, time.monotonic() - t0


def test_smoke_preset_end_to_end_through_the_cli(smoke):
    out, r, seconds = smoke
    assert seconds < 60, f"smoke preset took {seconds:.1f} s"
    assert "| Final |" in r.stdout
    v = _cli("validate", str(out / "mobilevla_cot.jsonl"), "--check-files")
    assert v.returncode == 0, v.stdout + v.stderr
    trajs = sorted(p.name for p in (out / "trajectories").iterdir())
    assert trajs == ["quard-crawl-train-000", "r2r-1", "r2r-2", "r2r-3"]
    for name in trajs:
        t = json.loads((out / "trajectories" / name / "trajectory.json").read_text())
        assert t["split"] == "train" and t["success"] and t["source"] == "sim-expert"
        assert (out / "trajectories" / name / "semantic_map.json").is_file()
    recs = [json.loads(line) for line in (out / "mobilevla_cot.jsonl").read_text().splitlines()]
    assert {r["granularity"] for r in recs} == {"episode", "step", "nav"}
    assert {r["provenance"]["suite"] for r in recs} == {"r2r", "quard"}
    assert all(r["split"] == "train" and r["provenance"]["source_split"] == "train" for r in recs)
    assert all(r["provenance"]["source"] == "sim-expert" and r["provenance"]["teacher"] == "template" for r in recs)
    assert any(r["action"]["behavior"] == "crawl" for r in recs if r["granularity"] == "step")
    stats = json.loads((out / "stats.json").read_text())
    assert stats["final"]["total"] == len(recs) == stats["rows"][-1]["retained"]
    assert stats["generated"] == stats["planned"] == stats["rows"][0]["input"]
    assert (out / "stats.md").read_text().startswith("| Filtering Stage |")
    assert (out / "review" / "index.html").is_file()


def test_smoke_preset_rerun_reuses_everything(smoke):
    out, _, _ = smoke
    before = (out / "mobilevla_cot.jsonl").read_bytes()
    stamp = {p: p.stat().st_mtime_ns for p in (out / "trajectories").glob("*/trajectory.json")}
    r = _cli("generate", "--record", "smoke", "--out", str(out), "--no-progress")
    assert r.returncode == 0, r.stderr
    assert "0 teacher calls" in r.stderr and "reused" in r.stderr
    assert (out / "mobilevla_cot.jsonl").read_bytes() == before
    assert {p: p.stat().st_mtime_ns for p in stamp} == stamp  # no trajectory was recorded again
    r = _cli("generate", "--record", "smoke", "--out", str(out), "--no-progress", "--mix", "episode=1,step=1,nav=1")
    assert r.returncode == 2 and "mix" in r.stderr  # resume with another plan refused


def test_hallucination_check_reads_the_semantic_map_file(smoke):
    out, _, _ = smoke
    sources = load_sources([out / "trajectories"])
    src = next(s for s in sources if s.key == "r2r-1")
    sm = json.loads((src.folder / "semantic_map.json").read_text())
    in_map = {canonical(o["category"]) for o in sm["objects"]}
    assert src.traj.extras["semantic_map"] and all(isinstance(o, dict) for o in src.traj.extras["semantic_map"])
    assert set(src.traj.extras["rooms"]) == {r["type"] for r in sm["rooms"]}
    plan = plan_requests(sources, DataConfig())
    req = next(r for r in plan if r.traj_key == "r2r-1" and r.granularity == "step")
    assert set(req.scene_objects) >= in_map  # the whole map, not only what came into view
    seen = {canonical(o.category) for s in src.traj.steps for o in s.objects_in_view}
    named = {canonical(m) for m in lexicon_for(req.scene_objects, req.scene_rooms).mentions(req.instruction)}
    only_in_map = sorted(in_map - seen - named)
    absent = sorted(canonical(c) for c in OBJECT_CATEGORIES if canonical(c) not in in_map and canonical(c) not in ("door", "window"))
    assert only_in_map and absent
    target = req.targets[0] if req.targets else ""

    def reply(obj: str) -> str:
        return f"<think>I head for the {target} and pass the {obj} on my way.</think><answer>{req.expert_answer}</answer>"

    vocab, qc = BehaviorVocab(), DataConfig().qc
    ok = check(req, reply(only_in_map[0].replace("_", " ")), {}, vocab=vocab, qc=qc)
    assert ok.failed_stage != "safety" or ok.reason != "hallucinated object", ok.detail
    bad = check(req, reply(absent[0]), {}, vocab=vocab, qc=qc)
    assert (bad.failed_stage, bad.reason) == ("safety", "hallucinated object") and absent[0] in bad.detail


def test_preset_episodes_are_train_only(monkeypatch):
    from mobilevla.data import simsource
    from mobilevla.tasks import suites

    eps = simsource.preset_episodes("smoke")
    assert [s for s, _ in eps] == ["r2r", "r2r", "r2r", "quard"]
    assert all(e.split == "train" and e.robot == "go2" and e.max_steps <= 120 for _, e in eps)
    real = suites.build_episodes

    def leaky(suite, split, n=None, data=None):
        out = real(suite, split, n, data)
        out[0].spec.split = "val_unseen"
        return out

    monkeypatch.setattr(suites, "build_episodes", leaky)
    with pytest.raises(ValueError, match="val_unseen"):
        simsource.preset_episodes("smoke")


def test_quard_goal_inside_a_target_moves_to_its_approach_point():
    import math

    from mobilevla.data.simsource import _approach_goal
    from mobilevla.tasks.quard import quard_episode

    spec = quard_episode("go_to", "train", 0)
    moved = _approach_goal(spec)
    tgt = spec.scene_options["extra_objects"][0]
    d = math.dist(moved.goal_xy, tgt["position"][:2])
    assert 0.5 * tgt["size"][0] < d < 0.5 * tgt["size"][0] + 0.6
    assert moved.params["approach_xy"] == [round(v, 4) for v in moved.goal_xy]
    assert _approach_goal(quard_episode("crawl", "train", 0)).goal_xy == quard_episode("crawl", "train", 0).goal_xy


def test_semantic_map_list_in_extras_still_works(tmp_path):
    from mobilevla.data.synthetic import write_corridor_trajectory

    write_corridor_trajectory(tmp_path / "ep0", "ep0")
    (src,) = load_sources([tmp_path / "ep0"])
    assert {o["category"] for o in src.traj.extras["semantic_map"]} >= {"chair", "sofa"}
    t = json.loads((tmp_path / "ep0" / "trajectory.json").read_text())
    t["extras"]["semantic_map"] = "missing.json"
    (tmp_path / "ep0" / "trajectory.json").write_text(json.dumps(t))
    with pytest.raises(ValueError, match="semantic_map"):
        load_sources([tmp_path / "ep0"])


def test_the_rationale_names_the_instructions_last_mentioned_object_as_the_target(tmp_path):
    """"... past the gray chair ... past the black nightstand. Stop next to the pink chair.": the
    goal is the chair, mentioned first *and* last. The template's goal sentence must name it, not
    the last object mentioned for the first time (the nightstand); real expert trajectories of
    the quick preset's episodes whose goal category occurs earlier in the instruction."""
    import glob
    import re

    from mobilevla.data.engine import generate
    from mobilevla.data.lexicon import Lexicon
    from mobilevla.experiments.episodes import tiny_vln_episodes
    from mobilevla.experiments.presets import PRESETS
    from mobilevla.sim.config import SimConfig
    from mobilevla.sim.env import MobileVLAEnv
    from mobilevla.sim.expert import record_expert_trajectory

    assert Lexicon().targets("Walk past the gray chair, then past the black nightstand. Stop next to the pink chair.")[-1] == "chair"
    assert Lexicon().targets("Walk to the tv. Stop next to the sofa.") == ["tv", "sofa"]
    lex = Lexicon()
    picked = []
    for e in tiny_vln_episodes("r2r", "train", 40, PRESETS["quick"]):
        m = re.search(r"Stop next to the \w+ ([a-z ]+)\.$", e.spec.instruction)
        if m and lex.mentions(e.spec.instruction)[-1] != canonical(m.group(1)):
            picked.append((e.spec, canonical(m.group(1))))
        if len(picked) == 2:
            break
    assert len(picked) == 2, "the quick preset's first 40 train episodes should hold two such instructions"
    env = MobileVLAEnv(SimConfig(render=True, image_size=32))
    for spec, _ in picked:
        record_expert_trajectory(env, spec, tmp_path / "t" / spec.episode_id, suite="r2r")
    env.close()
    res = generate(load_sources(sorted(glob.glob(str(tmp_path / "t" / "*")))), tmp_path / "data",
                   DataConfig(mix={"episode": 1.0, "step": 1000.0, "nav": 0.0}), progress=False)
    goal = {spec.episode_id: g for spec, g in picked}
    recs = [json.loads(line) for line in open(res.dataset) if '"granularity": "step"' in line or '"granularity":"step"' in line]
    assert recs
    for r in recs:
        m = re.search(r"(?:get to|target is|heading for) the ([a-z ]+?)(?: by way of|,|\.)", r["output"])
        assert m and canonical(m.group(1)) == goal[r["episode_id"]], (r["instruction"], r["output"][:120])


@pytest.mark.parametrize("goal_check,claim_range", [(False, None), (True, None), (False, 3.0)], ids=["default", "goal-check", "claim-3m"])
def test_each_decision_of_the_rationale_is_one_token_shared_by_all_its_phrasings(smoke, goal_check, claim_range):
    """template-v3: the goal's visibility is "The goal is" + "not" / "in" and the step's decision
    opens with "I" (the stop) or "So" (a move), whatever phrasing the sample's generator picks,
    so that greedy decoding is not pulled to the one answer with fewer surface forms (v2 wrote
    "The green stool is not in view yet": the mass of "not in view" split over the colour words).
    With a claim range the goal is "in" only that close, and a goal seen farther is "not" with
    its place after it. On the smoke preset's real expert trajectories, against the simulator's
    labels."""
    from mobilevla.data.template_teacher import TemplateTeacher

    out, _, _ = smoke
    plan = plan_requests(load_sources([out / "trajectories"]), DataConfig(mix={"episode": 0.0, "step": 1000.0, "nav": 0.0}))
    steps = [q for q in plan if q.granularity == "step" and q.suite == "r2r"]
    assert len(steps) > 20
    teacher = TemplateTeacher(goal_check=goal_check, goal_claim_range_m=claim_range)
    seen_states, decisions, far = set(), set(), 0
    for q in steps:
        think = teacher.annotate(q).text.split("<think>")[1].split("</think>")[0]
        goal = q.facts["goal"].removeprefix("the ").split(" in the ")[0].replace("_", " ")
        dists = [o["distance_m"] for o in q.facts["objects"] if f"{o.get('color') or ''} {o['category']}".strip().replace("_", " ") == goal]
        in_view = bool(dists) and (claim_range is None or min(dists) <= claim_range)
        sentence = next(s for s in think.split(". ") if s.startswith("The goal is"))
        assert sentence.startswith("The goal is in " if in_view else "The goal is not "), (goal, q.facts["objects"], think)
        if dists and not in_view:  # seen beyond the claim range: "not", then where it is
            assert f"{min(dists):g} m" in sentence, sentence
            far += 1
        elif not in_view:
            assert sentence.startswith("The goal is not in "), sentence
        stop = json.loads(q.expert_answer)["behavior"] == "stop"
        last = think.rsplit(". ", 1)[-1]
        assert last.startswith("I " if stop else "So I "), (q.expert_answer, think)
        if goal_check and in_view:  # the goal is listed before it is claimed, with its colour
            listed = think.find(goal, think.index(". ") + 2)  # after the goal sentence
            assert 0 <= listed < think.index(sentence), think
        seen_states.add(in_view)
        decisions.add(stop)
    assert seen_states == {True, False} and decisions == {True, False}
    assert (far > 0) == (claim_range is not None)
