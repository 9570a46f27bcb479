"""``mobilevla serve`` and ``mobilevla robot`` (argparse only at import; heavy imports in handlers)."""

from __future__ import annotations

import argparse
import json
import logging
import sys


def add_parser(subparsers: argparse._SubParsersAction, name: str) -> None:
    if name == "serve":
        _add_serve(subparsers)
    elif name == "robot":
        _add_robot(subparsers)
    else:
        raise ValueError(f"mobilevla.deploy.cli has no command {name!r}")


# ---------------------------------------------------------------------- serve
def _add_serve(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("serve", help="the remote policy server (WebSocket + msgpack, docs/protocol.md)",
                       description="Serve a checkpoint to robots over WebSocket (binary msgpack frames, no pickle).")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--checkpoint", help="a MobileVLAPolicy checkpoint directory (save_pretrained)")
    src.add_argument("--scripted", metavar="CMDS",
                     help="no model: answer with 'vx,vy,omega[,behavior];...' in turn (robot bring-up)")
    p.add_argument("--host", default="127.0.0.1", help="interface to bind (default loopback; 0.0.0.0 for the LAN)")
    p.add_argument("--port", type=int, default=8765)
    p.add_argument("--api-key", default=None, help="require 'X-API-Key: KEY' or 'Authorization: Api-Key KEY' (visible in ps: "
                   "prefer --api-key-file or env MOBILEVLA_API_KEY)")
    p.add_argument("--api-key-file", default=None, help="read the API key from the first line of this file")
    p.add_argument("--device", default=None, help="torch device for the model (cpu, cuda, cuda:1)")
    p.add_argument("--max-batch", type=int, default=8)
    p.add_argument("--batch-window-ms", type=float, default=5.0)
    p.add_argument("--max-frame-mb", type=float, default=16.0)
    p.add_argument("--control-rate-hz", type=float, default=4.0)
    p.add_argument("--max-instruction-chars", type=int, default=None, help="longer instructions get bad_request (default 4096)")
    p.add_argument("--max-history-entries", type=int, default=None, help="longer histories get bad_request (default 32)")
    p.add_argument("--no-openpi", action="store_true", help="refuse frames without the protocol envelope (openpi requests)")
    p.add_argument("-v", "--verbose", action="store_true")
    p.set_defaults(func=_run_serve)


def _run_serve(args: argparse.Namespace) -> int:
    import asyncio
    import os

    from .config import ServerConfig
    from .server import PolicyServer

    from .apikey import is_loopback, resolve_api_key

    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    limits = {k: v for k, v in (("max_instruction_chars", args.max_instruction_chars),
                                ("max_history_entries", args.max_history_entries)) if v is not None}
    cfg = ServerConfig(host=args.host, port=args.port, max_batch=args.max_batch, batch_window_ms=args.batch_window_ms,
                       max_frame_bytes=int(args.max_frame_mb * 1024 * 1024), control_rate_hz=args.control_rate_hz,
                       openpi=not args.no_openpi, **limits)
    try:
        api_key = resolve_api_key(args.api_key, args.api_key_file)
    except ValueError as e:
        print(f"mobilevla serve: error: {e}", file=sys.stderr)
        return 2
    if api_key is None and not is_loopback(cfg.host):
        print(f"mobilevla serve: warning: listening on {cfg.host} without an API key: anyone on that network can drive "
              "the robots (use --api-key-file or MOBILEVLA_API_KEY)", file=sys.stderr)
    if args.checkpoint:
        if not os.path.isdir(args.checkpoint):
            raise FileNotFoundError(f"checkpoint directory not found: {args.checkpoint}")
        from .backends import MobileVLABackend

        backend = MobileVLABackend.from_checkpoint(args.checkpoint, device=args.device, control_rate_hz=args.control_rate_hz)
    else:
        from .backends import ScriptedBackend

        backend = ScriptedBackend.parse(args.scripted)
    server = PolicyServer(backend, cfg, api_key=api_key)
    meta = server.metadata
    print(f"serving {meta.get('model_id')} on ws://{cfg.host}:{cfg.port} (protocol v{meta['protocol_version']}, "
          f"GET /healthz, API key {'required' if api_key else 'off'})", flush=True)
    try:
        asyncio.run(server.serve())
    except KeyboardInterrupt:
        pass
    return 0


# ---------------------------------------------------------------------- robot
def _add_robot(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("robot", help="the robot-side runtime (sim, Go2, G1) and the SDK twin")
    rs = p.add_subparsers(dest="robot_command", metavar="SUBCOMMAND")
    r = rs.add_parser("run", help="sense -> server -> safety -> controller, until stopped",
                      description="Run the robot-side loop against a policy server.")
    r.add_argument("--server", required=True, help="ws://HOST:PORT of 'mobilevla serve'")
    r.add_argument("--robot", choices=["sim", "go2", "g1"], required=True)
    r.add_argument("--instruction", required=True)
    r.add_argument("--api-key", default=None, help="the server's API key (visible in ps: prefer --api-key-file or env "
                   "MOBILEVLA_API_KEY)")
    r.add_argument("--api-key-file", default=None, help="read the API key from the first line of this file")
    r.add_argument("--interface", default="eth0", help="go2/g1: the network interface wired to the robot (lo for the twin)")
    r.add_argument("--domain", type=int, default=0, help="go2/g1: DDS domain id (real robots: 0)")
    r.add_argument("--sim-robot", choices=["go2", "g1"], default="go2", help="sim: the simulated embodiment")
    r.add_argument("--episode", default=None, help="sim: an EpisodeSpec JSON file (default: a sampled val_unseen episode)")
    r.add_argument("--image-size", type=int, default=64, help="sim: camera resolution (square)")
    r.add_argument("--camera", choices=["realsense", "twin"], default="realsense",
                   help="go2/g1: RGB-D source (twin: the simulator twin's rendered camera, see 'robot twin')")
    r.add_argument("--twin-frames", default=None,
                   help="go2/g1 with --camera twin: the twin's frame file (default: derived from robot and domain)")
    r.add_argument("--rate", type=float, default=4.0, help="decisions per second (0: as fast as possible)")
    r.add_argument("--watchdog", type=float, default=0.75, help="stop when no fresh command within this many seconds")
    r.add_argument("--steps", type=int, default=0, help="stop after N decisions (0: no limit)")
    r.add_argument("--duration", type=float, default=0.0, help="stop after S seconds (0: no limit)")
    r.add_argument("--give-up-after", type=float, default=0.0, help="end when the server is unreachable this long (0: never)")
    r.add_argument("--stop-on-stop", action="store_true", help="end when the policy says 'stop'")
    r.add_argument("--stop-confirmations", type=int, default=None,
                   help="a stop is obeyed when the policy says stop again after this many forward steps "
                        "(0: at once; default: what the server advertises, the checkpoint's)")
    r.add_argument("--turn-commitment", action=argparse.BooleanOptionalAction, default=None,
                   help="a turn on the spot keeps its direction until the policy does something else or has turned "
                        "a full circle (default: what the server advertises, the checkpoint's)")
    r.add_argument("--latency-out", default=None, help="write the latency summary (JSON) here")
    r.add_argument("-v", "--verbose", action="store_true")
    r.set_defaults(func=_run_robot)
    t = rs.add_parser("twin", help="the simulated Go2/G1 answering the Unitree SDK's RPC services over DDS")
    t.add_argument("--robot", choices=["go2", "g1"], default="go2")
    t.add_argument("--domain", type=int, default=1)
    t.add_argument("--interface", default="lo")
    t.add_argument("--log", default=None)
    t.add_argument("--duration", type=float, default=0.0)
    t.add_argument("--episode", default=None, help="an EpisodeSpec JSON file (scene + start pose)")
    t.add_argument("--frames", default=None, help="where to publish the camera frames")
    t.add_argument("--camera-hz", type=float, default=10.0)
    t.add_argument("--image-size", type=int, default=64)
    t.set_defaults(func=_run_twin)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def _run_twin(args: argparse.Namespace) -> int:
    from .dds_twin import main

    argv = ["--robot", args.robot, "--domain", str(args.domain), "--interface", args.interface, "--duration", str(args.duration)]
    for flag, val in (("--log", args.log), ("--episode", args.episode), ("--frames", args.frames)):
        if val:
            argv += [flag, val]
    argv += ["--camera-hz", str(args.camera_hz), "--image-size", str(args.image_size)]
    return main(argv)


def _run_robot(args: argparse.Namespace) -> int:
    import signal

    from .apikey import resolve_api_key
    from .client import AuthError, PolicyClient
    from .config import RuntimeConfig
    from .robots import make_controller
    from .runtime import RobotRuntime
    from .safety import UnsafeLimits

    logging.basicConfig(level=logging.DEBUG if args.verbose else logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    try:
        api_key = resolve_api_key(args.api_key, args.api_key_file)
    except ValueError as e:
        print(f"mobilevla robot run: error: {e}", file=sys.stderr)
        return 2
    if args.robot == "sim":
        episode = None
        if args.episode:
            from .twin import load_episode

            episode = load_episode(args.episode)
        ctl = make_controller("sim", robot=args.sim_robot, episode=episode, image_size=args.image_size)
    else:
        camera = None
        if args.camera == "realsense":
            from .robots.cameras import RealSenseCamera

            camera = RealSenseCamera()
        ctl = make_controller(args.robot, network_interface=args.interface, domain_id=args.domain, camera=camera,
                              twin_frames=args.twin_frames)
    cfg = RuntimeConfig(watchdog_s=args.watchdog, control_rate_hz=args.rate, max_steps=args.steps,
                        max_duration_s=args.duration, give_up_after_s=args.give_up_after,
                        stop_on_stop_behavior=args.stop_on_stop, stop_confirmations=args.stop_confirmations,
                        turn_commitment=args.turn_commitment)
    client = PolicyClient(args.server, api_key=api_key,
                          request_timeout_s=cfg.request_timeout_s, open_timeout_s=cfg.open_timeout_s)

    def show(step) -> None:
        a = step.action
        print(f"step {step.step:4d}  vx={a.vx:+.2f} vy={a.vy:+.2f} w={a.omega:+.2f} {a.behavior:<10s} "
              f"{step.latency.total:6.1f} ms {','.join(step.safety)}", flush=True)

    rt = RobotRuntime(ctl, client, args.instruction, cfg, on_step=show)
    signal.signal(signal.SIGTERM, lambda *_: rt.request_stop())
    try:
        res = rt.run()
    except (AuthError, UnsafeLimits) as e:
        print(f"mobilevla robot run: error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        rt.request_stop()
        return 130
    print(f"\nended by: {res.ended_by}; decisions {res.steps}; reconnects {res.reconnects}; "
          f"watchdog stops {res.watchdog_trips}; safety {res.safety_counts}")
    info = ctl.info()
    if info:
        print("robot: " + json.dumps(info, default=str))
    if res.steps:
        print(res.latency.table(f"{args.robot} ({args.server})"))
    if args.latency_out:
        with open(args.latency_out, "w", encoding="utf-8") as fh:
            json.dump({"robot": args.robot, "decisions": res.steps, "ended_by": res.ended_by, "robot_info": info,
                       "summary": res.latency.summary()}, fh, indent=2, default=str)
    if res.gave_up:
        print(f"mobilevla robot run: error: gave up: {res.ended_by}", file=sys.stderr)
        return 1
    return 0 if res.steps else 1
