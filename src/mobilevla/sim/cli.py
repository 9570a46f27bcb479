"""``mobilevla sim``: render a scene with a robot, roll out the expert, dump a semantic map.

Only argparse is imported at module level (``mobilevla --help`` stays fast).
"""

from __future__ import annotations

import argparse


def add_parser(subparsers: argparse._SubParsersAction, name: str) -> None:
    p = subparsers.add_parser(name, help="the MuJoCo simulator: render scenes and robots, expert rollouts")
    sub = p.add_subparsers(dest="sim_command", metavar="SIM_COMMAND")

    r = sub.add_parser("render", help="top-down map, ego RGB / depth frames and a GIF of an expert episode")
    r.add_argument("--robot", choices=("go2", "g1"), default="go2")
    r.add_argument("--scene-seed", type=int, default=0)
    r.add_argument("--split", default="train", help="train | val_seen | val_unseen | test (checked against the seed)")
    r.add_argument("--rooms", type=int, default=None, help="number of rooms (1-6); default: drawn from the seed")
    r.add_argument("--size", type=int, default=256, help="ego image size in pixels (64-640)")
    r.add_argument("--steps", type=int, default=120, help="at most this many expert steps")
    r.add_argument("--episode-seed", type=int, default=0)
    r.add_argument("--video", choices=("gif", "mp4"), default="gif")
    r.add_argument("--out", required=True, help="output folder")
    r.set_defaults(func=_render)

    ro = sub.add_parser("rollout", help="record expert trajectories (the data engine's input)")
    ro.add_argument("--robot", choices=("go2", "g1"), default="go2")
    ro.add_argument("--split", default="train")
    ro.add_argument("--episodes", type=int, default=4)
    ro.add_argument("--scenes", type=int, default=None)
    ro.add_argument("--rooms", type=int, default=None)
    ro.add_argument("--size", type=int, default=128)
    ro.add_argument("--seed", type=int, default=0)
    ro.add_argument("--no-frames", action="store_true", help="labels only (no rendering)")
    ro.add_argument("--perturb", type=float, default=0.0, metavar="RATE",
                    help="DART noise injection: chance per navigation step of 1-3 random commands (0: off)")
    ro.add_argument("--out", required=True)
    ro.set_defaults(func=_rollout)

    m = sub.add_parser("map", help="write a scene's semantic map (JSON)")
    m.add_argument("--scene-seed", type=int, default=0)
    m.add_argument("--rooms", type=int, default=None)
    m.add_argument("--out", required=True, help="output .json file")
    m.set_defaults(func=_map)

    def _help(args: argparse.Namespace) -> int:
        p.print_help()
        return 0

    p.set_defaults(func=_help)


def _scene_options(args) -> dict:
    return {"n_rooms": args.rooms} if args.rooms else {}


def _render(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    import numpy as np
    from PIL import Image

    from .config import SimConfig
    from .env import MobileVLAEnv
    from .episode import sample_episodes_in_scene
    from .expert import ExpertPolicy
    from .render import depth_to_image, render_topdown, write_video

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    eps = sample_episodes_in_scene(args.scene_seed, 1, args.robot, split=args.split, seed=args.episode_seed,
                                   scene_options=_scene_options(args), min_geodesic_m=2.0, max_steps=args.steps)
    if not eps:
        eps = sample_episodes_in_scene(args.scene_seed, 1, args.robot, split=args.split, seed=args.episode_seed,
                                       scene_options=_scene_options(args), min_geodesic_m=0.5, max_steps=args.steps)
    if not eps:
        raise SystemExit(f"mobilevla sim render: scene {args.scene_seed} has no room for an episode")
    ep = eps[0]
    env = MobileVLAEnv(SimConfig(robot=args.robot, image_size=args.size))
    try:
        obs, info = env.reset(options={"episode": ep})
        expert = ExpertPolicy(env)
        expert.reset()
        frames, first, most = [], None, -1
        for _ in range(args.steps):
            depth_img = depth_to_image(obs.depth[-1])
            frames.append(np.concatenate([obs.rgb[-1], depth_img], axis=1))
            n_view = len(info["objects_in_view"])
            if n_view > most:  # the README frame: the step with the most objects in view
                most, first = n_view, (obs.rgb[-1], depth_img)
                Image.fromarray(env.render_view("chase", 480)).save(out / "chase.png")
            action, _ = expert.act(info)
            obs, r, term, trunc, info = env.step(action)
            if term or trunc:
                break
        Image.fromarray(first[0]).save(out / "ego_rgb.png")
        Image.fromarray(first[1]).save(out / "ego_depth.png")
        Image.fromarray(obs.rgb[-1]).save(out / "ego_rgb_last.png")
        Image.fromarray(env.render_view("overview", 480)).save(out / "overview.png")
        p = env.pose
        top = render_topdown(env.scene, reference_path=expert.reference_path, agent_path=[q[:2] for q in env.positions],
                             pose=(p.x, p.y, p.yaw), goal=env.goal_xy, navgrid=env.navgrid)
        Image.fromarray(top).save(out / "topdown.png")
        video = write_video(frames, out / f"ego.{args.video}", fps=4)
        (out / "semantic_map.json").write_text(json.dumps(env.scene.semantic_map(), indent=1), encoding="utf-8")
        (out / "episode.json").write_text(ep.to_json(), encoding="utf-8")
        print(json.dumps({"out": str(out), "scene": env.scene.scene_id, "robot": args.robot, "steps": info["step"],
                          "stopped": info["stopped"], "success": info["success"],
                          "geodesic_distance_m": round(info["geodesic_distance_m"], 3),
                          "files": sorted(f.name for f in out.iterdir()), "video": video.name}))
    finally:
        env.close()
    return 0


def _rollout(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from .config import SimConfig
    from .env import MobileVLAEnv
    from .episode import sample_episodes
    from .expert import Perturbation, record_expert_trajectory

    out = Path(args.out)
    perturb = Perturbation(rate=args.perturb, seed=args.seed) if args.perturb > 0 else None
    eps = sample_episodes(args.split, args.episodes, args.robot, n_scenes=args.scenes, seed=args.seed, scene_options=_scene_options(args))
    env = MobileVLAEnv(SimConfig(robot=args.robot, image_size=args.size, render=not args.no_frames))
    ok = 0
    try:
        for ep in eps:
            traj = record_expert_trajectory(env, ep, out / ep.episode_id, perturb=perturb)
            ok += traj.success
            print(json.dumps({"episode_id": ep.episode_id, "steps": len(traj.steps), "success": traj.success}))
    finally:
        env.close()
    print(json.dumps({"episodes": len(eps), "success": ok, "out": str(out)}))
    return 0


def _map(args: argparse.Namespace) -> int:
    import json
    from pathlib import Path

    from .scenes import generate_scene

    scene = generate_scene(args.scene_seed, None, _scene_options(args))
    Path(args.out).write_text(json.dumps(scene.semantic_map(), indent=1), encoding="utf-8")
    print(f"{args.out}: {scene.scene_id}, {len(scene.rooms)} rooms, {len(scene.objects)} objects")
    return 0
