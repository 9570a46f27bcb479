"""Expert demonstrations of every task family (data.simsource, data.plan_expert) and the data
engine's records and per-family QC on them, on the real simulator."""

from __future__ import annotations

import json

import pytest

from mobilevla.data.config import DataConfig
from mobilevla.data.engine import generate, load_sources
from mobilevla.data.simsource import QUARD_EXPERT_TASKS, EnvPool, family_episodes, folder_name, preset_items, record_episode
from mobilevla.sim.robots import ROBOTS
from mobilevla.tasks.manipulation import G1_TASKS
from mobilevla.tasks.quard_rules import QUARD_TASKS
from mobilevla.tasks.suites import build_episodes, make_env


def test_every_quard_task_is_demonstrated_and_the_expert_succeeds_on_the_train_split():
    from mobilevla.sim.expert import run_expert

    assert sorted(QUARD_EXPERT_TASKS) == sorted(QUARD_TASKS)
    env = make_env("go2", 32)
    try:
        for ep in build_episodes("quard", "train", 2):
            res = run_expert(env, ep.spec)
            assert res["success"], (ep.episode_id, res["steps"])
            if ep.meta["task"] == "unload":
                assert any(lab.action.behavior == "unload" for lab in res["labels"])
                assert res["info"]["held_object"] is None  # the ball was released over the tray
            if ep.meta["task"] == "crawl":
                assert any(lab.action.behavior == "crawl" for lab in res["labels"])
    finally:
        env.close()


def test_every_g1_scenario_and_task_is_demonstrated_by_its_plan_on_the_train_split(tmp_path):
    """One trial of each of the 12 scenario-task pairs, without rendering: success is the
    suite's G1 rule (Nav. and Manip.), and the labels carry the manipulation skills in order."""
    eps = family_episodes("g1", 12)
    assert sorted((e.meta["scenario"], e.meta["task"]) for e in eps) == sorted((s, t) for s, ts in G1_TASKS.items() for t in ts)
    env = make_env("g1", 32)
    try:
        from mobilevla.data.plan_expert import record_plan_trajectory

        for ep in eps:
            t = record_plan_trajectory(env, ep, tmp_path / ep.episode_id)
            g1 = t.extras["g1"]
            assert t.success and g1["nav_success"] and g1["manip_success"] and g1["failure"] is None, (ep.episode_id, g1)
            skills = [s.action.behavior for s in t.steps if s.action.behavior in ("reach", "grasp", "lift", "place")]
            first = [b for i, b in enumerate(skills) if i == 0 or skills[i - 1] != b]
            assert first[:3] == ["reach", "grasp", "lift"], first
            assert (first[-1] == "place") == (ep.meta["task"] in ("pick_place", "long_horizon")), first
            assert t.embodiment == "g1" and t.split == "train"
            assert {s.action.behavior for s in t.steps} <= set(ROBOTS["g1"].skills)
    finally:
        env.close()


def test_data_presets_cycle_every_task_of_every_family():
    items = preset_items("quick")
    fams = {s for s, _ in items}
    assert fams == {"r2r", "rxr", "quard", "g1"}
    quard = {e.spec.task.removeprefix("quard_") for s, e in items if s == "quard"}
    assert quard == set(QUARD_TASKS)
    g1 = {(e.meta["scenario"], e.meta["task"]) for s, e in items if s == "g1"}
    assert g1 == {(s, t) for s, ts in G1_TASKS.items() for t in ts}
    assert all(e.spec.split == "train" and e.spec.max_steps <= 200 for _, e in items)


@pytest.fixture(scope="module")
def engine_run(tmp_path_factory):
    """One demonstration per family (QUARD: unload and distinguish; G1: a pick-and-place),
    rendered at 32 px, annotated at the paper's mix by the data engine."""
    root = tmp_path_factory.mktemp("mt")
    quard = {e.spec.task: e for e in family_episodes("quard", 6)}
    items = [("r2r", family_episodes("r2r", 1)[0]), ("rxr", family_episodes("rxr", 1)[0]),
             ("quard", quard["quard_unload"]), ("quard", quard["quard_distinguish"]),
             ("g1", next(e for e in family_episodes("g1", 3) if e.meta["task"] == "pick_place"))]
    pool = EnvPool(32)
    try:
        for suite, ep in items:
            t = record_episode(pool, suite, ep, root / "t" / folder_name(suite, ep.episode_id))
            assert t.success, ep.episode_id
    finally:
        pool.close()
    res = generate(load_sources([root / "t"]), root / "data", DataConfig(), progress=False)
    recs = [json.loads(line) for line in res.dataset.read_text().splitlines()]
    return root, res, recs


def test_the_data_engine_writes_records_of_every_task_family(engine_run):
    root, res, recs = engine_run
    fams = {r["provenance"]["suite"] for r in recs}
    assert fams == {"r2r", "rxr", "quard", "g1"}
    for fam in fams:
        assert {r["granularity"] for r in recs if r["provenance"]["suite"] == fam} >= {"episode", "step"}, fam
    steps = [r for r in recs if r["granularity"] == "step"]
    for emb in ("go2", "g1"):  # each embodiment only its own behaviors
        got = {r["action"]["behavior"] for r in steps if r["embodiment"] == emb}
        assert got and got <= set(ROBOTS[emb].skills), (emb, got)
    assert {r["embodiment"] for r in recs if r["provenance"]["suite"] == "g1"} == {"g1"}
    g1_beh = {r["action"]["behavior"] for r in steps if r["embodiment"] == "g1"}
    assert g1_beh & {"reach", "grasp", "lift", "place"}
    plans = {r["trajectory_id"]: r["output"] for r in recs if r["granularity"] == "episode"}
    g1_plan = next(v for k, v in plans.items() if k.startswith("g1-"))
    assert "grasp; lift" in g1_plan and "place" in g1_plan
    assert "unload" in next(v for k, v in plans.items() if "unload" in k)


def test_qc_statistics_per_task_family(engine_run):
    root, res, recs = engine_run
    stats = json.loads((root / "data" / "stats.json").read_text())
    fam = stats["families"]
    assert set(fam) == {"r2r", "rxr", "quard", "g1"}
    assert sum(f["input"] for f in fam.values()) == stats["rows"][0]["input"]
    assert sum(f["retained"] for f in fam.values()) == stats["final"]["total"] == len(recs)
    for name, f in fam.items():
        n = sum(1 for r in recs if r["provenance"]["suite"] == name)
        assert f["retained"] == n == sum(f["final"][g] for g in ("episode", "step", "nav"))
    md = (root / "data" / "stats.md").read_text()
    assert md.startswith("| Filtering Stage |") and "| Task family |" in md
    assert all(f"| {name} |" in md for name in fam)


def test_qc_refuses_a_behavior_the_embodiment_does_not_have(engine_run):
    from mobilevla.data.quality import check
    from mobilevla.data.requests import plan_requests
    from mobilevla.types import BehaviorVocab

    root, _, _ = engine_run
    plan = plan_requests(load_sources([root / "t"]), DataConfig())
    vocab, qc = BehaviorVocab(), DataConfig().qc
    for emb, foreign in (("go2", "grasp"), ("g1", "crawl")):
        req = next(r for r in plan if r.granularity == "step" and r.embodiment == emb)
        reply = f'<think>I go on.</think><answer>{{"velocity": [0.0, 0.0, 0.0], "behavior": "{foreign}"}}</answer>'
        res = check(req, reply, {}, vocab=vocab, qc=qc)
        assert (res.failed_stage, res.reason) == ("action", "behavior not available to the embodiment"), (res.reason, res.detail)
        own = '<think>I go on.</think><answer>{"velocity": [0.0, 0.0, 0.0], "behavior": "stop"}</answer>'
        assert check(req, own, {}, vocab=vocab, qc=qc).failed_stage != "action"


def test_a_g1_instruction_splits_into_the_pick_and_the_carry():
    """Every G1 task's instruction as generated: pick is one part; search_pick, pick_place and
    long_horizon two, the second started by the behavior where the task's phase changes, and
    each part the instruction's own words (target and support with their colours in the first)."""
    from mobilevla.tasks.manipulation import g1_instruction_parts

    starts = {"pick": [None], "search_pick": [None, "reach"], "pick_place": [None, "transport"], "long_horizon": [None, "transport"]}
    for ep in family_episodes("g1", 12):
        text, task = ep.spec.instruction, ep.meta["task"]
        parts = g1_instruction_parts(text)
        assert [s for _, s in parts] == starts[task], (task, parts)
        assert all(p.endswith(".") and p[0].isupper() for p, _ in parts), parts
        words = " ".join(p for p, _ in parts).lower().replace(".", "").replace(",", "").replace(";", "").split()
        assert set(words) <= set(text.lower().replace(".", "").replace(",", "").replace(";", "").split()), (text, parts)
        name = text.split("up the ")[-1].split(" on the ")[0] if task != "search_pick" else text.split("Find the ")[1].split(";")[0]
        assert name in parts[0][0], (name, parts)  # the target, with its colour, in the first part
    assert g1_instruction_parts("Go to the green ball.") == [("Go to the green ball.", None)]


def test_task_parts_give_every_step_of_an_episode_without_route_parts_its_sentence(engine_run):
    """DataConfig.task_parts: a G1 pick-and-place step carries "Pick up the ... ." until the
    object is carried, then "Place it on the ... ."; a QUARD step (and a VLN one without route
    parts) its whole instruction; with the instruction-part teacher the rationale opens with it."""
    from mobilevla.data.config import TeacherConfig
    from mobilevla.data.requests import plan_requests

    root, _, _ = engine_run
    src = load_sources([root / "t"])
    reqs = plan_requests(src, DataConfig(mix={"step": 1.0}, task_parts=True))
    g1 = sorted((r for r in reqs if r.suite == "g1"), key=lambda r: r.step_index)
    assert g1 and all("instruction_part" in r.facts for r in reqs)
    first = next(r.step_index for r in g1 if r.facts["action"]["behavior"] == "transport")
    pick, place = g1[0].facts["instruction_part"], g1[-1].facts["instruction_part"]
    assert pick.startswith("Pick up the ") and place.startswith("Place it on the ")
    assert all(r.facts["instruction_part"] == (pick if r.step_index < first else place) for r in g1 if not r.id.count("view"))
    for r in reqs:
        if r.suite != "g1":
            assert r.facts["instruction_part"] == r.instruction.strip(), r.id
    assert all("instruction_part" not in r.facts for r in plan_requests(src, DataConfig(mix={"step": 1.0})))
    res = generate(src, root / "data-parts", DataConfig(task_parts=True, teacher=TeacherConfig(instruction_part=True)), progress=False)
    recs = [json.loads(line) for line in res.dataset.read_text().splitlines()]
    g1_steps = [r for r in recs if r["granularity"] == "step" and r["provenance"]["suite"] == "g1"]
    assert g1_steps and all(r["output"].startswith("<think>Now: ") for r in recs if r["granularity"] in ("step", "nav"))
    assert {r["output"][len("<think>Now: "):].split(".")[0] + "." for r in g1_steps} == {pick[:1].lower() + pick[1:], place[:1].lower() + place[1:]}


def test_a_g1_plan_recorded_with_premature_reaches_walks_on_and_trains_on_the_recovery(tmp_path):
    """ExpertOptions.g1_reach_perturb: now and then, far from the site, the G1 reaches instead of
    walking (a policy's commonest G1 mistake). The reach fails out of reach, the plan walks on
    and still completes the trial; the same trial gets the same reaches; the data engine never
    trains on the reach, and the step after it has it in its history with a walk as target."""
    from mobilevla.data.requests import plan_requests
    from mobilevla.data.simsource import G1_REACH_PERTURB_MIN_M, ExpertOptions

    ep = next(e for e in family_episodes("g1", 12) if e.meta["task"] == "pick_place")
    opts = ExpertOptions(g1_reach_perturb=0.3)
    pool = EnvPool(32)
    try:
        t = record_episode(pool, "g1", ep, tmp_path / "t" / folder_name("g1", ep.episode_id), opts)
        again = record_episode(pool, "g1", ep, tmp_path / "again", opts)
        clean = record_episode(pool, "g1", ep, tmp_path / "clean")
    finally:
        pool.close()
    g1 = t.extras["g1"]
    assert t.success and g1["nav_success"] and g1["manip_success"], g1
    bad = [s for s in t.steps if s.perturbed]
    assert len(bad) >= 2 and not any(s.perturbed for s in clean.steps)
    assert [s.perturbed for s in t.steps] == [s.perturbed for s in again.steps]
    for s in bad:
        assert s.action.behavior == "reach" and s.action.velocity == (0.0, 0.0, 0.0)
        assert s.distance_to_goal_m > G1_REACH_PERTURB_MIN_M
        assert not s.skill["ok"] and "out of reach" in s.skill["reason"]
    assert list(t.extras["perturbation"]["behaviors"]) == ["reach"]
    reqs = {r.step_index: r for r in plan_requests(load_sources([tmp_path / "t"]), DataConfig(mix={"step": 1.0}))
            if r.granularity == "step"}
    assert not any(s.step_index in reqs for s in bad)
    after = [t.steps[i + 1] for i, s in enumerate(t.steps[:-1]) if s.perturbed and not t.steps[i + 1].perturbed]
    assert after
    for s in after:
        r = reqs[s.step_index]
        assert r.history[-1]["action"]["behavior"] == "reach"
        assert r.expert_action["behavior"] == "locomotion"


def test_the_premature_reach_setting_reaches_only_g1_recordings_and_is_checked():
    from dataclasses import replace

    from mobilevla.experiments.episodes import expert_options
    from mobilevla.experiments.presets import PRESETS

    p = replace(PRESETS["multitask"], expert_g1_reach_perturb=0.05)
    opts = expert_options(p)
    pert = opts.g1_perturbation()
    assert pert is not None and pert.rate == 0.05 and pert.behaviors == ("reach",)
    assert opts.expert_kwargs("r2r")["perturb"].behaviors == ()  # navigation keeps its turns and veers
    assert expert_options(PRESETS["multitask"]).g1_perturbation() is None
    with pytest.raises(ValueError, match="expert_g1_reach_perturb"):
        replace(PRESETS["multitask"], expert_g1_reach_perturb=1.5)
    from mobilevla.sim.expert import Perturbation

    with pytest.raises(ValueError, match="behaviors"):
        Perturbation(behaviors=("stop",))
    # a skill the robot does not have is refused before the episode is played
    from mobilevla.sim.expert import run_expert
    from mobilevla.sim.episode import sample_episodes
    from mobilevla.sim.env import MobileVLAEnv
    from mobilevla.sim.config import SimConfig

    env = MobileVLAEnv(SimConfig(render=False))
    try:
        ep = sample_episodes("train", 1, "go2", scene_options={"max_rooms": 1}, seed=3)[0]
        with pytest.raises(ValueError, match="not skills of the go2"):
            run_expert(env, ep, perturb=Perturbation(behaviors=("reach",)))
    finally:
        env.close()


def test_g1_phase_goals_name_the_furniture_of_each_phase_and_claim_it_only_in_view(engine_run, tmp_path):
    """DataConfig.g1_phase_goals: until the object is carried, a G1 pick-and-place rationale
    names the target on its support ("the purple book on the beige table") and says whether
    that support is in view; from the first transport, the furniture it goes to. The claim is
    "in" exactly where the phase's furniture, colour and category, is among the objects in view."""
    import shutil

    from mobilevla.data.config import TeacherConfig
    from mobilevla.data.requests import plan_requests
    from mobilevla.data.template_teacher import TemplateTeacher
    from mobilevla.tasks.manipulation import g1_instruction_parts

    root, _, _ = engine_run
    src = load_sources([root / "t"])
    reqs = plan_requests(src, DataConfig(mix={"step": 1.0, "nav": 1.0}, g1_phase_goals=True))
    g1 = sorted((r for r in reqs if r.suite == "g1" and "view" not in r.id), key=lambda r: r.step_index)
    (pick, _), (carry, _) = g1_instruction_parts(g1[0].instruction)
    support = "the " + pick.rstrip(".").rsplit(" on the ", 1)[1]  # "Pick up the purple book on the beige table."
    dest = "the " + carry.rstrip(".").rsplit(" on the ", 1)[1]
    target = "the " + pick.rstrip(".").removeprefix("Pick up the ")
    first = next(r.step_index for r in g1 if r.facts["action"]["behavior"] == "transport")
    assert support != dest
    for r in g1:
        want = (support, target) if r.step_index < first else (dest, dest)
        assert (r.facts["goal"], r.facts["goal_target"]) == want, (r.id, r.facts["goal"])
    teacher = TemplateTeacher()
    seen = {"in": 0, "not": 0}
    for r in g1:
        text = teacher.annotate(r).text
        goal = r.facts["goal"].removeprefix("the ")
        in_view = any(f"{o['color']} {o['category'].replace('_', ' ')}" == goal for o in r.facts["objects"])
        assert r.facts["goal_target"].removeprefix("the ") in text.split(".")[0], text
        assert ("The goal is in " in text) == in_view, (r.id, text)
        assert not in_view or f"the {goal}, " in text, text
        seen["in" if in_view else "not"] += 1
    assert seen["in"] and seen["not"], seen  # both outcomes occur in the trial
    assert all("goal_target" not in r.facts for r in reqs if r.suite != "g1")
    off = [r for r in plan_requests(src, DataConfig(mix={"step": 1.0})) if r.suite == "g1"]
    g1_goal = next(s.traj.goal_description for s in src if s.traj.suite == "g1")  # "the purple book in the kitchen"
    assert off and all(r.facts["goal"] == g1_goal and "goal_target" not in r.facts for r in off)
    res = generate(src, root / "data-g1-goals", DataConfig(g1_phase_goals=True, teacher=TeacherConfig()), progress=False)
    assert any(support in json.loads(line)["output"] for line in res.dataset.read_text().splitlines())
    # a trial whose scene map has no objects is refused, naming the folder
    g1_dir = next(p for p in (root / "t").iterdir() if p.name.startswith("g1"))
    broken = tmp_path / g1_dir.name
    shutil.copytree(g1_dir, broken, ignore=shutil.ignore_patterns("*.png", "*.npy", "*.npz"))
    (broken / "semantic_map.json").write_text("{}", encoding="utf-8")
    with pytest.raises(ValueError, match=g1_dir.name):
        plan_requests(load_sources([broken]), DataConfig(mix={"step": 1.0}, g1_phase_goals=True))
