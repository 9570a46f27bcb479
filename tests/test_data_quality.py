"""The four QC stages on real failure cases, the deterministic fixes, and the statistics table."""

from __future__ import annotations

import json

import pytest

from mobilevla.data.config import DataConfig, QCConfig
from mobilevla.data.quality import check, statistics, statistics_markdown
from mobilevla.data.requests import SourceTrajectory, mix_counts, plan_requests
from mobilevla.data.synthetic import write_corridor_trajectory
from mobilevla.types import BehaviorVocab, TaskAction

VOCAB = BehaviorVocab()
QC = QCConfig()


@pytest.fixture(scope="module")
def reqs(tmp_path_factory):
    d = tmp_path_factory.mktemp("traj") / "ep0"
    write_corridor_trajectory(d, "ep0")
    src = [SourceTrajectory.load(d)]
    plan = [r for g in ("episode", "step", "nav") for r in plan_requests(src, DataConfig(mix={g: 1.0}))]
    by = {}
    for r in plan:
        by.setdefault(r.granularity, r)
    # a forward step (vx 0.5) for the safety cases
    by["fwd"] = next(r for r in plan if r.granularity == "step" and r.expert_action["velocity"][0] > 0)
    return by


GOOD_THINK = "I am heading for the table past the red chair. The way ahead is clear. So I move forward."


def step_reply(vel, beh="locomotion", think=GOOD_THINK):
    return f"<think>{think}</think><answer>{json.dumps({'velocity': vel, 'behavior': beh})}</answer>"


def run(req, text, meta=None, **kw):
    return check(req, text, meta or {}, vocab=VOCAB, qc=kw.pop("qc", QC), **kw)


def test_good_step_reply_is_retained(reqs):
    r = reqs["fwd"]
    res = run(r, step_reply(r.expert_action["velocity"]))
    assert res.retained, (res.reason, res.detail)
    assert res.action.vx == pytest.approx(r.expert_action["velocity"][0])


@pytest.mark.parametrize("text,reason", [
    ("<think>ok</think><answer>x", "malformed tags"),
    ("<think>a</think><think>b</think><answer>{}</answer>", "malformed tags"),
    ("Sure! <think>a</think><answer>stop</answer>", "malformed tags"),
    ("<think>  </think><answer>stop</answer>", "empty reasoning or answer"),
    ("plain text with no tags at all", "malformed tags"),
])
def test_format_stage_broken_tags(reqs, text, reason):
    res = run(reqs["nav"], text)
    assert (res.failed_stage, res.reason) == ("format", reason)


def test_format_stage_missing_fields_and_truncation(reqs):
    r = reqs["fwd"]
    res = run(r, '<think>table ahead</think><answer>{"velocity":[0.5,0,0]}</answer>')
    assert (res.failed_stage, res.reason) == ("format", "missing fields")
    assert "behavior" in res.detail
    res = run(r, "<think>table ahead</think><answer>go forward</answer>")
    assert (res.failed_stage, res.reason) == ("format", "missing fields")
    res = run(r, step_reply([0.5, 0, 0]), {"finish_reason": "length"})
    assert (res.failed_stage, res.reason) == ("format", "truncated reply")


def test_raw_stage_counts_refusals_and_errors(reqs):
    assert run(reqs["fwd"], "", {"refusal": "I can't help"}).reason == "teacher refused"
    assert run(reqs["fwd"], "", {"error": "timeout"}).failed_stage == "raw"


@pytest.mark.parametrize("answer,reason", [
    ('{"velocity":[NaN,0,0],"behavior":"locomotion"}', "non-finite command"),
    ('{"velocity":[0.5,0,Infinity],"behavior":"locomotion"}', "non-finite command"),
    ('{"velocity":[4.0,0,0],"behavior":"locomotion"}', "out-of-range command"),
    ('{"velocity":[0.2,0,-9],"behavior":"locomotion"}', "out-of-range command"),
    ('{"velocity":[0.2,0,0],"behavior":"moonwalk"}', "unknown behavior"),
    ('{"velocity":[0.2,0],"behavior":"locomotion"}', "invalid command"),
    ('{"velocity":["fast",0,0],"behavior":"locomotion"}', "invalid command"),
])
def test_action_stage_step(reqs, answer, reason):
    res = run(reqs["fwd"], f"<think>{GOOD_THINK}</think><answer>{answer}</answer>")
    assert (res.failed_stage, res.reason) == ("action", reason), res.detail


def test_the_commandable_range_is_the_simulated_robots_own():
    """A command the simulator's robot executes as given is never refused as out of range (the
    G1 expert's 0.5 m/s sidestep onto its manipulation site), and one beyond it always is."""
    from mobilevla.sim.robots import ROBOTS

    for emb in ("go2", "g1"):
        lim, sim = QC.limits(emb), ROBOTS[emb].limits
        assert (lim.vx, lim.vy, lim.omega) == (sim.vx, sim.vy, sim.omega), emb
    assert QC.limits("g1").contains(TaskAction(0.1, -0.5, 0.0, "locomotion"))
    assert not QC.limits("g1").contains(TaskAction(0.1, -0.55, 0.0, "locomotion"))


def test_action_stage_nav_grammar_and_plan(reqs):
    res = run(reqs["nav"], "<think>the table is ahead</think><answer>walk a bit towards it</answer>")
    assert (res.failed_stage, res.reason) == ("action", "invalid nav command")
    res = run(reqs["episode"], "<think>the table in the kitchen</think><answer>move forward 100 cm; dance</answer>")
    assert (res.failed_stage, res.reason) == ("action", "invalid plan")


def test_safety_stage(reqs):
    r = reqs["fwd"]
    free = r.facts["obstacle_ahead_m"]
    fast = QCConfig(max_safe_speed=0.4)
    assert run(r, step_reply([0.5, 0, 0]), qc=fast).reason == "unsafe speed"
    near = QCConfig(horizon_s=free / 0.5 + 1.0)  # 0.5 m/s for that long crosses the free distance
    res = run(r, step_reply([0.5, 0, 0]), qc=near)
    assert (res.failed_stage, res.reason) == ("safety", "command into obstacle")
    res = run(r, step_reply([0.5, 0, 0], think="I walk on. The corridor is long. So I move forward."))
    assert (res.failed_stage, res.reason) == ("safety", "irrelevant reasoning")
    res = run(r, step_reply([0.5, 0, 0], think="The table is past the piano and the bathtub. So I move forward."))
    assert (res.failed_stage, res.reason) == ("safety", "hallucinated object")
    assert "bathtub" in res.detail and "piano" in res.detail
    nav = reqs["nav"]
    res = run(nav, "<think>the table is ahead</think><answer>move forward 900 cm</answer>")
    assert nav.facts["obstacle_ahead_m"] < 9
    assert (res.failed_stage, res.reason) == ("safety", "command into obstacle")


def test_manual_stage_auto_verifier_and_verdicts(reqs):
    r = reqs["fwd"]
    res = run(r, step_reply([0.2, 0, 0]))
    assert (res.failed_stage, res.reason) == ("manual", "action mismatch")
    res = run(r, step_reply([0.5, 0, 0], think="The table is ahead. So I stop here."))
    assert (res.failed_stage, res.reason) == ("manual", "reasoning-action mismatch")
    res = run(r, step_reply([0.5, 0, 0], think="The green chair is near the table. So I move forward."))
    assert (res.failed_stage, res.reason) == ("manual", "visual inconsistency")
    res = run(r, step_reply([0.5, 0, 0]), verdict={"id": r.id, "verdict": "reject", "reason": "hallucination"})
    assert (res.failed_stage, res.reason, res.manual) == ("manual", "hallucination", "human-reject")
    res = run(r, step_reply([0.2, 0, 0]), verdict={"id": r.id, "verdict": "accept"})
    assert res.retained and res.manual == "human-accept"  # a human accept overrides the auto verifier
    assert run(r, step_reply([0.2, 0, 0]), qc=QCConfig(auto_verify=False)).retained


def test_deterministic_fixes(reqs):
    r = reqs["fwd"]
    text = '```\n<THINK>' + GOOD_THINK + '</THINK><Answer>{"vx": "50 cm/s", "vy": 0, "omega": "0 deg/s", "behavior": "Locomotion"}</Answer>\n```'
    res = run(r, text)
    assert res.retained, (res.reason, res.detail)
    assert res.action.vx == pytest.approx(0.5) and res.action.behavior == "locomotion"
    assert {"code-fence", "tag-case", "velocity-keys", "unit-cm/s", "unit-deg/s", "behavior-case"} <= set(res.fixes)
    assert res.output.endswith('<answer>{"velocity":[0.5,0.0,0.0],"behavior":"locomotion"}</answer>')
    nav = reqs["nav"]
    amount = nav.expert_answer
    metres = amount.replace("move forward ", "Move forward ").replace(" cm", " cm.")
    res = run(nav, f"<think>the table, as instructed</think><answer>{metres}</answer>")
    assert res.retained and res.output.endswith(f"<answer>{amount}</answer>") and "nav-format" in res.fixes
    if amount.startswith("move forward"):
        cm = float(amount.split()[2])
        res = run(nav, f"<think>the table, as instructed</think><answer>move forward {cm / 100:g} m</answer>")
        assert res.retained and "unit-m" in res.fixes
    # ambiguous: a linear unit on omega is not guessed
    res = run(r, f'<think>{GOOD_THINK}</think><answer>{{"velocity":[0.5,0,"3 m/s"],"behavior":"locomotion"}}</answer>')
    assert res.failed_stage == "action"


def test_statistics_table_layout(reqs):
    r = reqs["fwd"]
    results = [run(r, step_reply([0.5, 0, 0])), run(r, "<think>x"), run(r, step_reply([9.0, 0, 0])), run(r, "", {"error": "e"})]
    st = statistics(results)
    rows = {row["stage"]: row for row in st["rows"]}
    assert [row["input"] for row in st["rows"]] == [4, 3, 2, 1, 1]
    assert rows["format"]["retained"] == 2 and rows["format"]["main_reason"] == "malformed tags"
    assert rows["action"]["retained_pct"] == 50.0
    assert st["final"] == {"total": 1, "episode": 0, "step": 1, "nav": 0}
    md = statistics_markdown(st)
    assert md.splitlines()[0] == "| Filtering Stage | Input | Retained | Ret. | Primary Removal Reason |"
    assert "| Action validation | 2 | 1 | 50.0% | out-of-range command |" in md
    assert "| Final | 1 | 1 | 100.0% | 0 episode / 1 step / 0 navigation |" in md


def test_mix_counts_follow_the_paper_ratio():
    c = mix_counts({"episode": 100, "step": 10000, "nav": 10000}, {"episode": 18, "step": 78, "nav": 38})
    assert c == {"episode": 100, "step": 433, "nav": 211}
    assert mix_counts({"episode": 5, "step": 0, "nav": 50}, {"episode": 1, "step": 1, "nav": 2}) == {"episode": 5, "step": 0, "nav": 10}
    assert mix_counts({"episode": 5, "step": 9, "nav": 9}, {"episode": 0, "step": 1, "nav": 1})["episode"] == 0
