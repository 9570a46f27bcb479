"""Manual verification (review queue, HTML page, verdict import) and the importers."""

from __future__ import annotations

import gzip
import json
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

from mobilevla.data.config import DataConfig
from mobilevla.data.convert import import_authors_jsonl, import_quard_log, import_r2r_ce
from mobilevla.data.engine import generate, import_verdicts, load_sources
from mobilevla.data.synthetic import write_corridor_trajectory
from mobilevla.schema import validate_file
from mobilevla.trajectory import Trajectory


def _run(tmp_path):
    for k in range(2):
        write_corridor_trajectory(tmp_path / "t" / f"ep{k}", f"ep{k}", seed=k)
    return generate(load_sources([tmp_path / "t"]), tmp_path / "out", DataConfig(), progress=False)


def test_review_queue_html_and_verdict_import(tmp_path):
    res = _run(tmp_path)
    out = tmp_path / "out"
    queue = [json.loads(l) for l in (out / "review" / "queue.jsonl").read_text().splitlines()]
    n = res.stats["final"]["total"]
    assert len(queue) == n and all(q["reasoning"] and q["answer"] for q in queue)
    page = (out / "review" / "index.html").read_text()
    first = queue[0]
    assert f"src='../{first['frames'][0]}'" in page and (out / first["frames"][0]).is_file()
    assert first["id"] in page and "download verdicts.jsonl" in page
    verdicts = tmp_path / "v.jsonl"
    verdicts.write_text(json.dumps({"id": queue[0]["id"], "verdict": "reject", "reason": "hallucination"}) + "\n"
                        + json.dumps({"id": queue[1]["id"], "verdict": "accept"}) + "\n")
    stats = import_verdicts(out, verdicts)
    manual = stats["rows"][-1]
    assert manual["stage"] == "manual" and manual["input"] - manual["retained"] == 1 and manual["main_reason"] == "hallucination"
    ids = [json.loads(l)["id"] for l in (out / "mobilevla_cot.jsonl").read_text().splitlines()]
    assert queue[0]["id"] not in ids and len(ids) == n - 1
    assert "human-accept" in (out / "mobilevla_cot.jsonl").read_text()
    # a rerun of generate keeps the verdicts
    res2 = generate(load_sources([tmp_path / "t"]), out, DataConfig(), progress=False)
    assert res2.stats["final"]["total"] == n - 1 and res2.requested == 0


def test_bad_verdict_files_name_file_line_field(tmp_path):
    _run(tmp_path)
    bad = tmp_path / "bad.jsonl"
    bad.write_text('{"id": "x", "verdict": "accept"}\n{"id": "r2r-ep0-episode", "verdict": "maybe"}\n')
    with pytest.raises(ValueError, match=r"bad.jsonl:2: verdict"):
        import_verdicts(tmp_path / "out", bad)
    bad.write_text('{"id": "nope", "verdict": "accept"}\n')
    r = subprocess.run([sys.executable, "-m", "mobilevla.cli", "data", "review", "import", str(bad), "--out", str(tmp_path / "out")],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2 and "nope" in r.stderr


def test_import_authors_jsonl(tmp_path):
    src = tmp_path / "authors"
    (src / "features").mkdir(parents=True)
    np.save(src / "features" / "rgb.npy", np.zeros((4, 8), np.float32))
    good = {"id": "step-0001", "split": "train", "granularity": "step", "instruction": "Approach the chair slowly.",
            "observation": {"rgb": {"features": "features/rgb.npy"}},
            "output": '<think>The chair is ahead.</think><answer>{"velocity":[0.2,0.0,0.0],"behavior":"locomotion"}</answer>',
            "action": {"velocity": [0.2, 0.0, 0.0], "behavior": "locomotion"}}
    bad = dict(good, id="step-0002", output="<think>no answer</think>")
    val = dict(good, id="step-0003", split="val")
    f = src / "data.jsonl"
    f.write_text("\n".join(json.dumps(x) for x in (good, bad, val)) + "\n")
    n, problems = import_authors_jsonl(f, tmp_path / "ds", train_only=True)
    assert n == 1 and len(problems) == 1 and problems[0].startswith(f"{f}:2: output")
    out = tmp_path / "ds" / "mobilevla_cot.jsonl"
    assert list(validate_file(out, check_files=True)) == []
    rec = json.loads(out.read_text())
    assert rec["observation"]["rgb"]["features"] == "obs/authors/features/rgb.npy" and rec["provenance"]["imported_from"].endswith(":1")


def test_import_quard_log_then_generate(tmp_path):
    log = tmp_path / "log"
    (log / "frames").mkdir(parents=True)
    lines = []
    for i in range(6):
        Image.fromarray(np.full((16, 16, 3), 40 * i, np.uint8)).save(log / "frames" / f"e1_{i}.png")
        beh = "crawl" if 2 <= i <= 3 else ("stop" if i == 5 else "locomotion")
        vel = [0.0, 0.0, 0.0] if beh == "stop" else [0.3, 0.0, 0.0]
        lines.append({"episode_id": "e1", "instruction": "Crawl under the bar and reach the red ball.", "step": i, "rgb": f"frames/e1_{i}.png",
                      "velocity": vel, "behavior": beh, "task": "crawl", "success": True, "obstacle_ahead_m": 2.0,
                      "objects": [{"category": "ball", "color": "red", "bearing_deg": 5, "distance_m": 3 - 0.4 * i}]})
    (log / "log.jsonl").write_text("\n".join(json.dumps(x) for x in lines) + "\n")
    folders = import_quard_log(log / "log.jsonl", tmp_path / "trajs")
    t = Trajectory.load(folders[0])
    assert t.suite == "quard" and len(t.steps) == 6 and t.steps[2].action.behavior == "crawl"
    res = generate(load_sources(folders), tmp_path / "out", DataConfig(mix={"episode": 1, "step": 5}), progress=False)
    recs = [json.loads(l) for l in res.dataset.read_text().splitlines()]
    assert {r["granularity"] for r in recs} == {"episode", "step"} and any(r.get("action", {}).get("behavior") == "crawl" for r in recs)
    bad = tmp_path / "bad.jsonl"
    bad.write_text(json.dumps({"episode_id": "e", "instruction": "x", "step": 0, "rgb": "a.png"}) + "\n")
    with pytest.raises(ValueError, match=r"bad.jsonl:1: velocity: missing"):
        import_quard_log(bad, tmp_path / "x")


def test_import_r2r_ce(tmp_path):
    eps = {"episodes": [{"episode_id": 7, "trajectory_id": 3, "scene_id": "mp3d/x/x.glb", "start_position": [0, 0, 0],
                         "start_rotation": [0, 0, 0, 1], "info": {"geodesic_distance": 1.0}, "goals": [{"position": [0, 0, -0.5], "radius": 3.0}],
                         "instruction": {"instruction_text": "Walk to the sofa and stop.", "instruction_tokens": [1]}, "reference_path": [[0, 0, 0]]},
                        {"episode_id": 8, "instruction": {"instruction_text": "No frames for me."}, "scene_id": "s"}]}
    gt = {"7": {"actions": [1, 1, 2, 0], "forward_steps": 2, "locations": [[0, 0, 0], [0, 0, -0.25], [0, 0, -0.5], [0, 0, -0.5]]},
          "8": {"actions": [0], "locations": [[0, 0, 0]]}}
    with gzip.open(tmp_path / "train.json.gz", "wt") as fh:
        json.dump(eps, fh)
    with gzip.open(tmp_path / "train_gt.json.gz", "wt") as fh:
        json.dump(gt, fh)
    (tmp_path / "frames" / "7" / "rgb").mkdir(parents=True)
    for i in range(4):
        Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(tmp_path / "frames" / "7" / "rgb" / f"{i:04d}.png")
    folders = import_r2r_ce(tmp_path / "train.json.gz", tmp_path / "train_gt.json.gz", tmp_path / "frames", tmp_path / "trajs")
    assert [f.name for f in folders] == ["r2r-7"]
    t = Trajectory.load(folders[0])
    assert t.split == "train" and [s.nav_action for s in t.steps] == ["move forward 25 cm", "move forward 25 cm", "turn left 15 degrees", "stop"]
    assert t.steps[1].pose.y == pytest.approx(0.25) and t.success
    res = generate(load_sources(folders), tmp_path / "out", DataConfig(mix={"nav": 1.0}), progress=False)
    navs = [json.loads(l)["nav_action"] for l in res.dataset.read_text().splitlines()]
    assert navs == ["move forward 50 cm", "turn left 15 degrees", "stop"]
