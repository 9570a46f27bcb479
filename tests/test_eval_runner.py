"""The evaluation runner: baselines on every suite, logs in the metrics' format, resume, workers."""

from __future__ import annotations

import json

import pytest

from mobilevla.cli import main
from mobilevla.eval.baselines import make_policy, register_policy
from mobilevla.eval.episode_log import read_json_any, read_jsonl
from mobilevla.eval.runner import RunConfig, run_suite
from mobilevla.types import PolicyOutput, TaskAction

LOG_KEYS = {"episode_id", "positions", "geodesic_distances", "stopped", "actions", "step_ms", "suite", "split", "success"}


def run(tmp_path, name, **kw):
    cfg = RunConfig(out=str(tmp_path / name), **kw)
    return run_suite(cfg), tmp_path / name


def test_oracle_on_r2r_logs_the_metrics_format_and_cli_reproduces_it(tmp_path, capsys):
    m, out = run(tmp_path, "r2r", policy="oracle", suite="r2r", split="val_unseen", episodes=3, dtw="exact")
    assert m["SR"] == 1.0 and m["OS"] == 1.0 and m["SPL"] > 0.9 and m["nDTW"] > 0.8 and m["NE"] < 1.0
    rows = [r for _, r in read_jsonl(out / "episodes.jsonl")]
    assert len(rows) == 3
    for r in rows:
        assert LOG_KEYS <= set(r)
        assert len(r["positions"]) == len(r["geodesic_distances"]) == r["steps"] + 1 == len(r["actions"]) + 1
        assert all(p[1] == 0.0 for p in r["positions"])  # y is up: the floor
        assert r["stopped"] and r["actions"][-1]["behavior"] == "stop"
    assert read_json_any(out / "metrics.json")["SR"] == 1.0
    assert json.loads((out / "config.json").read_text())["policy"] == "oracle"
    capsys.readouterr()
    assert main(["eval", "metrics", "--logs", str(out / "episodes.jsonl"), "--gt", str(out / "gt.json.gz"), "--dtw", "exact"]) == 0
    cli = json.loads(capsys.readouterr().out)
    for k in ("NE", "OS", "SR", "SPL", "nDTW", "SDTW", "PL"):
        assert cli[k] == pytest.approx(m[k])


def test_random_and_forward_score_far_below_the_oracle(tmp_path):
    o, _ = run(tmp_path, "o", policy="oracle", suite="rxr", split="val_unseen", episodes=4)
    f, _ = run(tmp_path, "f", policy="forward", suite="rxr", split="val_unseen", episodes=4)
    r, _ = run(tmp_path, "r", policy="random", suite="rxr", split="val_unseen", episodes=4)
    assert o["SR"] == 1.0
    assert f["SR"] <= 0.25 and r["SR"] <= 0.25
    assert f["nDTW"] < o["nDTW"] and r["nDTW"] < o["nDTW"]


def test_quard_oracle_succeeds_and_forward_does_not(tmp_path):
    o, out = run(tmp_path, "q", policy="oracle", suite="quard", split="val_unseen", episodes=1)
    q = o["QUARD"]
    assert list(q)[:6] == ["distinguish", "go_to", "go_avoid", "go_through", "crawl", "unload"]
    assert q["Average"] == 1.0
    rows = {r["task"]: r for _, r in read_jsonl(out / "episodes.jsonl")}
    assert any(a["behavior"] == "crawl" for a in rows["crawl"]["actions"])
    assert any(a["behavior"] == "unload" for a in rows["unload"]["actions"])
    assert len(rows["unload"]["actions"]) <= 60 and len(rows["go_to"]["actions"]) <= 80  # 15 s / 20 s
    f, _ = run(tmp_path, "qf", policy="forward", suite="quard", split="val_unseen", episodes=1)
    assert f["QUARD"]["Average"] <= 0.5 and f["QUARD"]["crawl"] == 0.0 and f["QUARD"]["unload"] == 0.0


def test_g1_oracle_and_failure_attribution(tmp_path):
    o, out = run(tmp_path, "g", policy="oracle", suite="g1", split="val_unseen", episodes=1)
    g = o["G1"]
    assert g["Full Avg"] >= 0.9
    for s in ("tabletop", "shelf", "cluttered"):
        assert g[s]["episodes"] == 4 and g[s]["tasks"] == 4
    r, _ = run(tmp_path, "gr", policy="random", suite="g1", split="val_unseen", episodes=1)
    assert r["G1"]["Full Avg"] == 0.0
    fails = sum(sum(r["G1"][s]["failures"].values()) for s in ("tabletop", "shelf", "cluttered"))
    assert fails == 12  # every failed episode is attributed to one cause


def test_resume_skips_logged_episodes_and_survives_a_torn_line(tmp_path):
    _, out = run(tmp_path, "res", policy="forward", suite="r2r", split="val_seen", episodes=2)
    log = out / "episodes.jsonl"
    first = log.read_text()
    with open(log, "a") as fh:
        fh.write('{"episode_id": "3", "positions": [[0')  # an interrupted write
    m, _ = run(tmp_path, "res", policy="forward", suite="r2r", split="val_seen", episodes=3)
    lines = log.read_text().splitlines()
    assert len(lines) == 3 and log.read_text().startswith(first)
    assert [json.loads(x)["episode_id"] for x in lines] == ["1", "2", "3"]
    assert m["episodes"] == 3
    with pytest.raises(ValueError, match="policy='forward'"):
        run(tmp_path, "res", policy="random", suite="r2r", split="val_seen", episodes=3)


def test_two_spawned_workers_give_the_same_episodes_as_one(tmp_path):
    a, out_a = run(tmp_path, "w1", policy="random", suite="r2r", split="val_unseen", episodes=2, seed=5)
    b, out_b = run(tmp_path, "w2", policy="random", suite="r2r", split="val_unseen", episodes=2, seed=5, workers=2)
    ra = {r["episode_id"]: r["positions"] for _, r in read_jsonl(out_a / "episodes.jsonl")}
    rb = {r["episode_id"]: r["positions"] for _, r in read_jsonl(out_b / "episodes.jsonl")}
    assert ra == rb and a["NE"] == pytest.approx(b["NE"])


class _TalkingPolicy:
    """A stand-in for a model policy: returns PolicyOutput with reasoning (the #8 interface)."""

    def __init__(self, seed=0):
        self.n = 0

    def reset(self, episode):
        self.n = 0
        assert episode.instruction

    def act(self, observation, info):
        self.n += 1
        a = TaskAction(0.5, 0.0, 0.0) if self.n < 3 else TaskAction.stop()
        return PolicyOutput(reasoning=f"step {self.n}: go ahead", answer="", action=a)


def test_a_registered_policy_plugs_in_and_its_reasoning_is_logged(tmp_path, capsys):
    register_policy("talking", _TalkingPolicy)
    _, out = run(tmp_path, "t", policy="talking", suite="r2r", split="train", episodes=1)
    (rec,) = [r for _, r in read_jsonl(out / "episodes.jsonl")]
    assert rec["reasoning"] == ["step 1: go ahead", "step 2: go ahead", "step 3: go ahead"] and rec["steps"] == 3
    with pytest.raises(ValueError, match="did you mean 'oracle'"):
        make_policy("oracel")
    assert main(["eval", "run", "--policy", "forward", "--suite", "r2r", "--split", "val_seen", "--episodes", "1",
                 "--out", str(tmp_path / "cli")]) == 0
    assert json.loads(capsys.readouterr().out.strip().splitlines()[-1])["episodes"] == 1


@pytest.mark.slow
@pytest.mark.parametrize("suite", ["r2r", "rxr", "quard", "g1"])
@pytest.mark.parametrize("split", ["train", "val_seen"])
def test_oracle_succeeds_on_every_suite_and_split(tmp_path, suite, split):
    m, _ = run(tmp_path, "s", policy="oracle", suite=suite, split=split, episodes=2 if suite in ("r2r", "rxr") else 1)
    score = m["QUARD"]["Average"] if suite == "quard" else m["G1"]["Full Avg"] if suite == "g1" else m["SR"]
    assert score >= 0.9


class _BatchedForward:
    """A batched policy: one act_batch call per lockstep step."""

    def __init__(self, seed=0):
        self.calls = []

    def reset(self, episode):
        pass

    def act_batch(self, observations, infos):
        self.calls.append(len(observations))
        return [TaskAction(1.0, 0.0, 0.0) if i["step"] < 3 + k else TaskAction.stop() for k, i in enumerate(infos)]


def test_batched_policy_plays_episodes_in_lockstep(tmp_path):
    from mobilevla.eval.runner import play_batch
    from mobilevla.tasks.suites import build_episodes, make_env

    eps = build_episodes("r2r", "val_unseen", 2)
    pol = _BatchedForward()
    envs = [make_env("go2"), make_env("go2")]
    recs = play_batch(envs, pol, eps)
    assert [r["steps"] for r in recs] == [4, 5]  # the second one stops a step later
    assert pol.calls == [2, 2, 2, 2, 1]
    register_policy("batched_forward", _BatchedForward)
    m, out = run(tmp_path, "b", policy="batched_forward", suite="r2r", split="val_unseen", episodes=2, batch_envs=2)
    assert [r["steps"] for _, r in read_jsonl(out / "episodes.jsonl")] == [4, 5] and m["episodes"] == 2


class _WalkThenStop:
    """A batched policy that walks a fixed number of steps per episode (by episode id), then
    stops: its decisions do not depend on which rows share a call."""

    def __init__(self, seed=0, lengths=None):
        self.lengths = dict(lengths or {})
        self.calls, self.started, self.released = [], [], []

    def reset(self, episode):
        self.started.append(episode.episode_id)

    def release(self, ids):
        self.released += list(ids)

    def act_batch(self, observations, infos):
        self.calls.append(len(observations))
        return [TaskAction(1.0, 0.0, 0.0) if i["step"] < self.lengths[i["episode_id"]] - 1 else TaskAction.stop() for i in infos]


def test_lockstep_slots_are_refilled_as_episodes_end_and_records_keep_episode_order(tmp_path):
    from mobilevla.eval.runner import play_batch
    from mobilevla.tasks.suites import build_episodes, make_env

    eps = build_episodes("r2r", "val_unseen", 3)
    ids = [e.episode_id for e in eps]
    pol = _WalkThenStop(lengths={ids[0]: 5, ids[1]: 1, ids[2]: 2})
    seen = []
    recs = play_batch([make_env("go2"), make_env("go2")], pol, eps, on_record=seen.append)
    assert [r["episode_id"] for r in recs] == ids and [r["steps"] for r in recs] == [5, 1, 2]
    # the second slot plays episode 1, then episode 2 as soon as episode 1 has stopped
    assert pol.calls == [2, 2, 2, 1, 1]
    assert pol.started == ids and pol.released == [ids[1], ids[2], ids[0]]
    assert [r["episode_id"] for r in seen] == ids  # handed on in episode order, each once
    assert all(r["batch"] == 2 and r["stopped"] for r in recs)
    # the runner logs them in episode order too, with the same steps whatever the slot count
    register_policy("walk_then_stop", lambda seed=0: _WalkThenStop(seed, pol.lengths))
    for slots in (1, 2, 3):
        m, out = run(tmp_path, f"slots{slots}", policy="walk_then_stop", suite="r2r", split="val_unseen", episodes=3, batch_envs=slots)
        rows = [r for _, r in read_jsonl(out / "episodes.jsonl")]
        assert [r["episode_id"] for r in rows] == ids and [r["steps"] for r in rows] == [5, 1, 2] and m["episodes"] == 3
