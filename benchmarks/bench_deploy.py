"""End-to-end decision latency and throughput of the policy server on loopback.

For 1, 2, 4 and 8 concurrent robots (threads, each with its own PolicyClient and websocket),
each sending decisions back to back: latency from request build to reply decoded (p50, p95,
p99) and decisions per second in total; side by side with in-process inference of the same
checkpoint (``act`` per decision, and ``act_batch`` of N). Protocol overhead = median
single-robot latency minus median in-process ``act`` latency.

    python benchmarks/bench_deploy.py [--decisions 40] [--checkpoint DIR]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).parent))


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--decisions", type=int, default=30, help="per robot")
    ap.add_argument("--checkpoint", default=None, help="default: a tiny random-init checkpoint")
    ap.add_argument("--robots", default="1,2,4,8")
    ap.add_argument("--no-record", action="store_true")
    args = ap.parse_args()
    import torch

    torch.set_num_threads(2)
    from mobilevla.deploy import protocol as P
    from mobilevla.deploy.backends import MobileVLABackend
    from mobilevla.deploy.client import PolicyClient
    from mobilevla.deploy.config import ServerConfig
    from mobilevla.deploy.latency import percentile
    from mobilevla.deploy.server import run_server_in_thread
    from mobilevla.deploy.testing import build_tiny_checkpoint, observation_for

    ckpt = args.checkpoint or str(build_tiny_checkpoint(Path(tempfile.mkdtemp()) / "tiny"))
    backend = MobileVLABackend.from_checkpoint(ckpt)
    meta = backend.metadata()
    obs_wire = observation_for(meta)
    obs = P.wire_to_observation(obs_wire)
    pol = backend.policy
    ns = [int(x) for x in args.robots.split(",")]
    rows = []
    # in-process
    for _ in range(3):
        pol.act(obs, "go to the kitchen")
    lat = []
    for _ in range(args.decisions):
        t = time.perf_counter()
        pol.act(obs, "go to the kitchen")
        lat.append((time.perf_counter() - t) * 1e3)
    rows.append(("in-process act", 1, percentile(lat, 50), percentile(lat, 95), percentile(lat, 99), 1e3 / (sum(lat) / len(lat))))
    for n in ns[1:]:
        reps = max(args.decisions // n, 5)
        t = time.perf_counter()
        for _ in range(reps):
            pol.act_batch([obs] * n, ["go to the kitchen"] * n)
        dt = time.perf_counter() - t
        rows.append((f"in-process act_batch({n})", n, dt / reps * 1e3, float("nan"), float("nan"), reps * n / dt))
    remote = {}
    with run_server_in_thread(backend, ServerConfig(port=0, max_batch=8, batch_window_ms=5.0)) as h:
        for n in ns:
            clients = [PolicyClient(h.url) for _ in range(n)]
            for c in clients:
                c.connect()
                c.infer(obs_wire, "go to the kitchen")  # warm-up
            lats: list[float] = []
            lock = threading.Lock()
            barrier = threading.Barrier(n + 1)

            def robot(c):
                mine = []
                barrier.wait()
                for _ in range(args.decisions):
                    t = time.perf_counter()
                    c.infer(obs_wire, "go to the kitchen")
                    mine.append((time.perf_counter() - t) * 1e3)
                with lock:
                    lats.extend(mine)

            ts = [threading.Thread(target=robot, args=(c,)) for c in clients]
            [t.start() for t in ts]
            barrier.wait()
            t0 = time.perf_counter()
            [t.join() for t in ts]
            wall = time.perf_counter() - t0
            for c in clients:
                c.close()
            remote[n] = n * args.decisions / wall
            rows.append((f"server, {n} robot(s)", n, percentile(lats, 50), percentile(lats, 95), percentile(lats, 99), remote[n]))
        # paired: in-process act and a remote decision alternately, so that load from other
        # processes hits both alike; overhead = median of the paired differences
        c = PolicyClient(h.url)
        c.connect()
        diffs = []
        for _ in range(args.decisions):
            t = time.perf_counter()
            pol.act(obs, "go to the kitchen")
            a = time.perf_counter() - t
            t = time.perf_counter()
            c.infer(obs_wire, "go to the kitchen")
            diffs.append((time.perf_counter() - t - a) * 1e3)
        c.close()
    overhead = percentile(diffs, 50)
    body = "| Setting | Robots | p50 (ms) | p95 (ms) | p99 (ms) | Decisions/s (total) |\n|---|---|---|---|---|---|\n"
    for name, n, a, b, c, d in rows:
        f = lambda v: "–" if v != v else f"{v:.1f}"
        body += f"| {name} | {n} | {f(a)} | {f(b)} | {f(c)} | {d:.1f} |\n"
    body += (f"\nProtocol overhead at the median (1 robot, loopback, paired with in-process act): {overhead:.2f} ms (target <= 5 ms).\n")
    if 4 in remote:
        body += f"Throughput with 4 robots / 1 robot: {remote[4] / remote[1]:.2f}x (target >= 2x, from batching).\n"
    body += f"\nCheckpoint: {'tiny random-init (deploy.testing.build_tiny_checkpoint)' if not args.checkpoint else args.checkpoint}; CPU, torch threads 2.\n"
    print(body)
    if not args.no_record:
        from _results import record

        record("deploy: policy server latency and throughput", "python benchmarks/bench_deploy.py", body)
    return 0


if __name__ == "__main__":
    sys.exit(main())
