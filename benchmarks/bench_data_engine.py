"""Data-engine throughput: records/s with the template teacher, and with an OpenAI-compatible
teacher served locally that holds each reply for a fixed delay, at several concurrency limits.

    python benchmarks/bench_data_engine.py [--trajectories 24] [--delay 0.1] [--no-record]
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import tempfile
import threading
import time
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))

from mobilevla.data.config import DataConfig  # noqa: E402
from mobilevla.data.engine import generate, load_sources  # noqa: E402
from mobilevla.data.synthetic import write_corridor_trajectory  # noqa: E402


def _echo(body: dict) -> str:
    user = body["messages"][1]["content"][0]["text"]
    think = "The instruction says: " + re.search(r"Instruction: (.*)", user).group(1) + " So I follow it."
    m = re.search(r"The executed plan was: (.*)", user) or re.search(r'"nav_command": "([^"]+)"', user)
    if m:
        return f"<think>{think}</think><answer>{m.group(1)}</answer>"
    b, w, vx, vy = re.search(r'"action": \{\s*"behavior": "(\w+)",\s*"omega": ([-\d.e]+),\s*"vx": ([-\d.e]+),\s*"vy": ([-\d.e]+)', user).groups()
    return f"<think>{think}</think><answer>{json.dumps({'velocity': [float(vx), float(vy), float(w)], 'behavior': b})}</answer>"


def serve(delay: float) -> ThreadingHTTPServer:
    class H(BaseHTTPRequestHandler):
        def log_message(self, *a):
            pass

        def do_POST(self):
            body = json.loads(self.rfile.read(int(self.headers["Content-Length"])))
            time.sleep(delay)
            data = json.dumps({"id": "x", "object": "chat.completion", "created": 0, "model": body["model"],
                               "choices": [{"index": 0, "finish_reason": "stop", "message": {"role": "assistant", "content": _echo(body)}}]}).encode()
            self.send_response(200)
            self.send_header("Content-Type", "application/json")
            self.send_header("Content-Length", str(len(data)))
            self.end_headers()
            self.wfile.write(data)

    httpd = ThreadingHTTPServer(("127.0.0.1", 0), H)
    httpd.daemon_threads = True
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    return httpd


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--trajectories", type=int, default=24)
    ap.add_argument("--delay", type=float, default=0.1, help="seconds the local server holds each reply")
    ap.add_argument("--api-records", type=int, default=48, help="samples per API run (a step-only mix)")
    ap.add_argument("--no-record", action="store_true")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_data_"))
    for k in range(args.trajectories):
        write_corridor_trajectory(tmp / "t" / f"ep{k}", f"ep{k}", seed=k, image_size=64)
    src = load_sources([tmp / "t"])
    rows = []
    t0 = time.perf_counter()
    res = generate(src, tmp / "template", DataConfig(), progress=False)
    dt = time.perf_counter() - t0
    rows.append(("template", "-", "-", res.planned, dt))
    httpd = serve(args.delay)
    url = f"http://127.0.0.1:{httpd.server_address[1]}/v1"
    for conc in (1, 2, 4, 8, 16):
        cfg = DataConfig(mix={"step": 1.0})
        cfg.teacher.kind, cfg.teacher.base_url, cfg.teacher.model, cfg.teacher.concurrency = "openai", url, "bench", conc
        cfg.teacher.cache = "off"
        few = load_sources([p.folder for p in src[: max(1, args.api_records // 17 + 1)]])
        t0 = time.perf_counter()
        res = generate(few, tmp / f"api{conc}", cfg, progress=False)
        dt = time.perf_counter() - t0
        rows.append(("openai (local server)", f"{args.delay:g} s", str(conc), res.planned, dt))
    httpd.shutdown()
    body = ["| teacher | reply delay | concurrency | records | seconds | records/s |", "|---|---|---:|---:|---:|---:|"]
    for name, delay, conc, n, dt in rows:
        body.append(f"| {name} | {delay} | {conc} | {n} | {dt:.2f} | {n / dt:.1f} |")
    body.append("")
    body.append(f"Whole engine (plan, teacher, QC, observation links, statistics, review page); template run on {args.trajectories} "
                f"synthetic trajectories (64 px frames) with the default 18:78:38 mix; API runs are step samples through the real "
                "openai client against a local server that holds each reply for the stated delay. Ideal API rate: concurrency / delay.")
    text = "\n".join(body)
    print(text)
    if not args.no_record:
        from _results import record

        record("data engine throughput", "python benchmarks/bench_data_engine.py", text)


if __name__ == "__main__":
    main()
