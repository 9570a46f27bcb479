"""The simulated robot behind the official Unitree SDK: our twin answers the SDK's own RPC
services over DDS, so that ``unitree_sdk2py``'s ``SportClient`` / ``LocoClient`` /
``G1ArmActionClient`` drive it exactly as they drive a real Go2 or G1.

* Go2: service ``sport`` (topics ``rt/api/sport/request`` and ``/response``, the SDK's
  ``unitree_api.msg.dds_.Request_`` / ``Response_`` types), the API ids of
  ``unitree_sdk2py.go2.sport.sport_api``; state published on ``rt/sportmodestate``
  (``unitree_go.msg.dds_.SportModeState_``) at 50 Hz.
* G1: the loco service (``g1_loco_api.LOCO_SERVICE_NAME``) and ``arm``; state on
  ``rt/odommodestate`` (same message type).

Run it in its own process (DDS then really goes over the loopback interface)::

    python -m mobilevla.deploy.dds_twin --robot go2 --domain 1 --interface lo --log twin.jsonl

The twin's physics is the MuJoCo simulator (``twin.RealtimeTwin`` over ``mobilevla.sim``),
stepped in real time: a Move is held for 1 s like on the real Go2, then the base stops by
itself; posture calls map onto the simulator's skills (StandDown -> sit height, StaticWalk ->
crawl, Euler pitch -> unload). The simulated camera is published as a frame file
(``--frames``, default ``twin.default_frames_path(robot, domain)``) that the robot side reads
with ``--camera twin``. Every handled request is appended to ``--log`` as JSON with the
simulator pose; on SIGTERM a last ``close`` record carries the final pose.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import threading
import time
from typing import Any, Callable

from .twin import RealtimeTwin, default_frames_path, load_episode

# Go2 sport api ids (unitree_sdk2py.go2.sport.sport_api)
GO2_POSTURE_APIS = {
    1001: "damp",
    1002: "stand",  # BalanceStand
    1004: "stand",  # StandUp
    1005: "down",  # StandDown
    1006: "stand",  # RecoveryStand
    1009: "sit",
    1010: "stand",  # RiseSit
    1061: "crawl",  # StaticWalk: the slow, low gait used for crawling under obstacles
    1062: "stand",  # TrotRun
    2049: "stand",  # ClassicWalk
}
G1_FSM_POSTURE = {0: "zero_torque", 1: "damp", 3: "sit", 200: "stand", 500: "stand", 702: "stand", 706: "stand", 801: "stand"}


class _EventLog:
    def __init__(self, path: str | None):
        self._fh = open(path, "a", encoding="utf-8") if path else None
        self._lock = threading.Lock()

    def write(self, **rec: Any) -> None:
        if self._fh is None:
            return
        with self._lock:
            self._fh.write(json.dumps(rec) + "\n")
            self._fh.flush()


def _make_server(name: str, api_version: str, handlers: dict[int, Callable[[str], tuple[int, str]]]):
    from unitree_sdk2py.rpc.server import Server

    class _TwinServer(Server):
        def Init(self) -> None:
            self._SetApiVersion(api_version)
            for api_id, fn in handlers.items():
                self._RegistHandler(api_id, fn, False)

    s = _TwinServer(name)
    s.Init()
    s.Start(False)
    return s


class DDSTwin:
    """Answers the SDK services for one robot (``go2`` or ``g1``) backed by the MuJoCo simulator."""

    def __init__(self, robot: str = "go2", log_path: str | None = None, control_hz: float = 50.0, state_hz: float = 50.0,
                 episode: Any = None, frames_path: str | None = None, camera_hz: float = 10.0, image_size: int = 64):
        if robot not in ("go2", "g1"):
            raise ValueError(f"robot must be go2 or g1, got {robot!r}")
        self.robot = robot
        self.twin = RealtimeTwin(robot, episode, hold_s=1.0, control_hz=control_hz, camera_hz=camera_hz,
                                 image_size=image_size, frames_path=frames_path,
                                 posture="down" if robot == "go2" else "damp", on_tick=self._on_tick)
        self.events = _EventLog(log_path)
        self.state_dt = 1.0 / state_hz
        self._next_pub = 0.0
        self._pub = None
        self.fsm_id = 1
        self.euler = [0.0, 0.0, 0.0]
        self._servers: list = []

    # ------------------------------------------------------------------ handlers
    def _log(self, service: str, api_id: int, parameter: str, code: int = 0) -> None:
        s = self.twin.snapshot()
        self.events.write(
            t=time.time(), service=service, api_id=api_id, parameter=parameter, code=code,
            posture=s.posture, pose=s.pose.to_list(), sim_t=s.t,
        )

    def _posture(self, service: str, api_id: int, posture: str) -> Callable[[str], tuple[int, str]]:
        def h(parameter: str) -> tuple[int, str]:
            self.twin.set_posture(posture)
            self._log(service, api_id, parameter)
            return 0, ""

        return h

    def _go2_move(self, parameter: str) -> tuple[int, str]:
        p = json.loads(parameter)
        vx, vy, vyaw = float(p["x"]), float(p["y"]), float(p["z"])
        code = 0
        if not all(math.isfinite(v) for v in (vx, vy, vyaw)):
            code = 3204  # RPC_ERR_SERVER_API_PARAMETER
        elif self.twin.state.posture in ("stand", "crawl"):
            self.twin.command(vx, vy, vyaw)
        self._log("sport", 1008, parameter, code)
        return code, ""

    def _go2_stop(self, parameter: str) -> tuple[int, str]:
        self.twin.halt()
        self._log("sport", 1003, parameter)
        return 0, ""

    def _go2_euler(self, parameter: str) -> tuple[int, str]:
        p = json.loads(parameter)
        self.euler = [float(p["x"]), float(p["y"]), float(p["z"])]
        with self.twin.lock:
            if self.twin.state.posture in ("stand", "unload"):
                self.twin.set_posture("unload" if abs(self.euler[1]) > 0.05 else "stand")
        self._log("sport", 1007, parameter)
        return 0, ""

    # G1 loco (g1_loco_api)
    def _g1_set_fsm(self, parameter: str) -> tuple[int, str]:
        fsm = int(json.loads(parameter)["data"])
        self.fsm_id = fsm
        self.twin.set_posture(G1_FSM_POSTURE.get(fsm, f"fsm{fsm}"))
        self._log("loco", 7101, parameter)
        return 0, ""

    def _g1_get_fsm(self, parameter: str) -> tuple[int, str]:
        self._log("loco", 7001, parameter)
        return 0, json.dumps({"data": self.fsm_id})

    def _g1_set_velocity(self, parameter: str) -> tuple[int, str]:
        p = json.loads(parameter)
        vx, vy, om = (float(v) for v in p["velocity"])
        duration = float(p.get("duration", 1.0))
        code = 0
        if not all(math.isfinite(v) for v in (vx, vy, om, duration)):
            code = 3204
        elif self.twin.state.posture == "stand":
            self.twin.command(vx, vy, om, hold_s=min(duration, 1.0e6))
        self._log("loco", 7105, parameter, code)
        return code, ""

    def _g1_simple(self, api_id: int) -> Callable[[str], tuple[int, str]]:
        def h(parameter: str) -> tuple[int, str]:
            self._log("loco", api_id, parameter)
            return 0, ""

        return h

    def _g1_arm_execute(self, parameter: str) -> tuple[int, str]:
        action_id = int(json.loads(parameter)["data"])
        from unitree_sdk2py.g1.arm.g1_arm_action_client import action_map

        names = {v: k for k, v in action_map.items()}
        self.twin.set_posture("stand" if action_id == 99 else f"arm:{names.get(action_id, action_id)}")
        self._log("arm", 7106, parameter)
        return 0, ""

    def _g1_arm_list(self, parameter: str) -> tuple[int, str]:
        from unitree_sdk2py.g1.arm.g1_arm_action_client import action_map

        self._log("arm", 7107, parameter)
        return 0, json.dumps(action_map)

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> "DDSTwin":
        from unitree_sdk2py.core.channel import ChannelPublisher
        from unitree_sdk2py.idl.unitree_go.msg.dds_ import SportModeState_  # noqa: F401

        if self.robot == "go2":
            from unitree_sdk2py.go2.sport import sport_api as api

            handlers: dict[int, Callable] = {i: self._posture("sport", i, p) for i, p in GO2_POSTURE_APIS.items()}
            handlers[api.SPORT_API_ID_MOVE] = self._go2_move
            handlers[api.SPORT_API_ID_STOPMOVE] = self._go2_stop
            handlers[api.SPORT_API_ID_EULER] = self._go2_euler
            self._servers.append(_make_server(api.SPORT_SERVICE_NAME, api.SPORT_API_VERSION, handlers))
            topic = "rt/sportmodestate"
        else:
            from unitree_sdk2py.g1.arm import g1_arm_action_api as arm
            from unitree_sdk2py.g1.loco import g1_loco_api as loco

            handlers = {
                loco.ROBOT_API_ID_LOCO_SET_FSM_ID: self._g1_set_fsm,
                loco.ROBOT_API_ID_LOCO_GET_FSM_ID: self._g1_get_fsm,
                loco.ROBOT_API_ID_LOCO_SET_VELOCITY: self._g1_set_velocity,
                loco.ROBOT_API_ID_LOCO_SET_BALANCE_MODE: self._g1_simple(loco.ROBOT_API_ID_LOCO_SET_BALANCE_MODE),
                loco.ROBOT_API_ID_LOCO_SET_STAND_HEIGHT: self._g1_simple(loco.ROBOT_API_ID_LOCO_SET_STAND_HEIGHT),
                loco.ROBOT_API_ID_LOCO_SET_ARM_TASK: self._g1_simple(loco.ROBOT_API_ID_LOCO_SET_ARM_TASK),
            }
            self._servers.append(_make_server(loco.LOCO_SERVICE_NAME, loco.LOCO_API_VERSION, handlers))
            arm_handlers = {
                arm.ROBOT_API_ID_ARM_ACTION_EXECUTE_ACTION: self._g1_arm_execute,
                arm.ROBOT_API_ID_ARM_ACTION_GET_ACTION_LIST: self._g1_arm_list,
            }
            self._servers.append(_make_server(arm.ARM_ACTION_SERVICE_NAME, arm.ARM_ACTION_API_VERSION, arm_handlers))
            topic = "rt/odommodestate"

        self._pub = ChannelPublisher(topic, SportModeState_)
        self._pub.Init()
        self.twin.start()  # the simulator thread: steps MuJoCo in real time, publishes the state
        return self

    def _state_msg(self):
        from unitree_sdk2py.idl.default import unitree_go_msg_dds__SportModeState_

        s = self.twin.snapshot()
        m = unitree_go_msg_dds__SportModeState_()
        m.position = [float(s.pose.x), float(s.pose.y), float(s.body_height)]
        m.velocity = [float(s.vel_world[0]), float(s.vel_world[1]), 0.0]  # world frame, like the Go2
        m.yaw_speed = float(s.yaw_rate)
        m.body_height = float(s.body_height)
        m.imu_state.rpy = [float(self.euler[0]), float(self.euler[1]), float(s.pose.yaw)]
        m.mode = {"damp": 0, "stand": 1, "down": 5, "sit": 10, "crawl": 3}.get(s.posture, 2)
        m.progress = float(s.t)
        return m

    def _on_tick(self, twin: RealtimeTwin) -> None:  # the simulator thread, after each step
        now = time.monotonic()
        if self._pub is not None and now >= self._next_pub:
            self._pub.Write(self._state_msg())
            self._next_pub = now + self.state_dt

    def close(self) -> None:
        self.twin.close()
        s = self.twin.snapshot()
        self.events.write(t=time.time(), service="twin", api_id=0, parameter="close", code=0, posture=s.posture,
                          pose=s.pose.to_list(), sim_t=s.t, moves=s.moves, ticks=s.ticks, frames=s.frames)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m mobilevla.deploy.dds_twin", description=__doc__.split("\n\n")[0])
    ap.add_argument("--robot", choices=["go2", "g1"], default="go2")
    ap.add_argument("--domain", type=int, default=1, help="DDS domain id (a real robot uses 0; keep the twin elsewhere)")
    ap.add_argument("--interface", default="lo", help="network interface for DDS (lo: loopback only)")
    ap.add_argument("--log", default=None, help="append every handled request to this JSONL file")
    ap.add_argument("--duration", type=float, default=0.0, help="exit after this many seconds (0: run until killed)")
    ap.add_argument("--episode", default=None, help="an EpisodeSpec JSON file (scene + start pose); default: a sampled val_unseen episode")
    ap.add_argument("--frames", default=None, help="camera frame file (default: twin.default_frames_path(robot, domain))")
    ap.add_argument("--camera-hz", type=float, default=10.0)
    ap.add_argument("--image-size", type=int, default=64)
    ap.add_argument("--control-hz", type=float, default=50.0, help="simulator steps per second (real time)")
    args = ap.parse_args(argv)
    import signal

    from unitree_sdk2py.core.channel import ChannelFactoryInitialize

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    ChannelFactoryInitialize(args.domain, args.interface)
    frames = args.frames or default_frames_path(args.robot, args.domain)
    episode = load_episode(args.episode) if args.episode else None
    twin = DDSTwin(args.robot, args.log, control_hz=args.control_hz, episode=episode, frames_path=frames,
                   camera_hz=args.camera_hz, image_size=args.image_size).start()
    p = twin.twin.pose()
    print(f"READY {args.robot} domain={args.domain} interface={args.interface} frames={frames} "
          f"pose={p.x:.3f},{p.y:.3f},{p.yaw:.3f} scene={twin.twin.episode.scene_seed}", flush=True)
    t_end = time.monotonic() + args.duration if args.duration > 0 else math.inf
    try:
        while time.monotonic() < t_end and not stop.is_set():
            stop.wait(0.1)
    except KeyboardInterrupt:
        pass
    twin.close()
    sys.stdout.flush()
    os._exit(0)  # the SDK's DDS threads are not joinable; exit without waiting for them


if __name__ == "__main__":
    sys.exit(main())
