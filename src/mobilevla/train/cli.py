"""``mobilevla train vision|sft|grpo``: vision pretraining of the tiny encoders, the supervised
stages, offline GRPO (and its baselines) and closed-loop GRPO in the simulator.

Only argparse is imported at module level; torch and the model load inside the handlers (the
parser reads the preset names from the light ``model.config``).

    mobilevla train vision --trajectories runs/demo-quick/trajectories --out runs/vision
    mobilevla train sft --stage long   --data long.jsonl --out runs/sft1 --set sft.encoder_init=runs/vision
    mobilevla train sft --stage long   --data long.jsonl --out runs/sft1
    mobilevla train sft --stage action --data step.jsonl --out runs/sft2 --init runs/sft1/final
    mobilevla train grpo               --data step.jsonl --out runs/grpo --init runs/sft2/final
    mobilevla train grpo ... --set grpo.objective=ppo          # the ablation baselines
    mobilevla train grpo --out runs/grpo-cl --init runs/sft2/final --set grpo.mode=closed_loop
    accelerate launch -m mobilevla.cli train sft ...            # several GPUs
"""

from __future__ import annotations

import argparse
import json
import sys


def _preset_names(tiny_cnn: bool = False) -> str:
    """The model presets' names (``model.config.MODEL_PRESETS``, the whole-system presets'
    models); ``tiny_cnn``: only those whose RGB encoder is the trainable ``tiny_cnn``."""
    from ..model.config import MODEL_PRESETS

    return ", ".join(n for n in MODEL_PRESETS.names() if not tiny_cnn or MODEL_PRESETS.get(n).rgb_encoder == "tiny_cnn")


def _common(p: argparse.ArgumentParser, data_required: bool = True) -> None:
    p.add_argument("--data", nargs="+", required=data_required, default=[], metavar="JSONL",
                   help="MobileVLA-CoT JSONL file(s)" + ("" if data_required else " (offline GRPO; closed-loop GRPO plays generated episodes)"))
    p.add_argument("--out", required=True, help="run directory (logs, checkpoints, final/)")
    p.add_argument("--config", default=None, help="YAML config (partial) applied over the preset")
    p.add_argument("--preset", default="tiny", help=f"config preset ({_preset_names()}; `mobilevla config presets` describes them)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help="dotted config override, e.g. sft.lr=1e-4 (repeatable)")
    p.add_argument("--init", default=None, metavar="CKPT", help="start from this policy (or training) checkpoint")
    p.add_argument("--resume", default=None, metavar="CKPT|auto", help="continue a run exactly (optimizer, schedule, RNG, data position)")
    p.add_argument("--root", default=None, help="folder observation paths resolve against (default: each JSONL's folder)")


def add_parser(subparsers: argparse._SubParsersAction, name: str) -> None:
    p = subparsers.add_parser(name, help="vision pretraining, supervised fine-tuning (two stages) and offline GRPO", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="train_command", metavar="{vision,sft,grpo}")
    vis = sub.add_parser("vision", help="pretrain the tiny RGB / depth encoders on recorded trajectories' object labels")
    vis.add_argument("--trajectories", nargs="+", required=True, metavar="DIR",
                     help="trajectory folders, or folders of them (e.g. a demo run's trajectories/)")
    vis.add_argument("--out", required=True, help="output folder (encoders.safetensors, vision_pretrain.json, log.jsonl)")
    vis.add_argument("--preset", default="tiny", help=f"config preset whose model the encoders are for ({_preset_names(tiny_cnn=True)})")
    vis.add_argument("--config", default=None, help="YAML config (partial) applied over the preset")
    vis.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help="dotted config override, e.g. model.image_size=96")
    vis.add_argument("--steps", type=int, default=800)
    vis.add_argument("--batch-size", type=int, default=32)
    vis.add_argument("--lr", type=float, default=1e-3)
    vis.add_argument("--seed", type=int, default=0)
    vis.add_argument("--no-progress", action="store_true")
    vis.set_defaults(func=_run_vision)
    sft = sub.add_parser("sft", help="supervised fine-tuning: stage 1 (long: episode+nav) or stage 2 (action: step + decoder)")
    _common(sft)
    sft.add_argument("--stage", choices=("long", "action"), default="action", help="long = L_CoT on episode/nav records; action = L_SFT on step records")
    sft.set_defaults(func=_run_sft)
    grpo = sub.add_parser("grpo", help="offline GRPO with the frozen decoder (or --set grpo.objective=ppo|reward_sft; "
                          "--set grpo.mode=closed_loop: rollouts in the simulator)")
    _common(grpo, data_required=False)
    grpo.set_defaults(func=_run_grpo)
    p.set_defaults(func=lambda a: (p.print_help(), 2)[1])


def _cfg(args):
    """The whole-system config: preset, then ``--config``, then ``--set`` overrides. The loader
    comes in as ``args.load_config`` from the top-level CLI (``mobilevla.cli``), which sits above
    every part; the training code only reads the sections it needs."""
    return args.load_config(preset=args.preset, path=args.config, overrides=args.overrides)


def _trajectory_folders(paths) -> list[str]:
    from pathlib import Path

    out = []
    for p in map(Path, paths):
        if (p / "trajectory.json").is_file():
            out.append(str(p))
        elif p.is_dir():
            out += sorted(str(d) for d in p.iterdir() if (d / "trajectory.json").is_file())
        else:
            raise SystemExit(f"mobilevla train vision: error: {p} is not a trajectory folder or a folder of them")
    if not out:
        raise SystemExit(f"mobilevla train vision: error: no trajectory.json under {', '.join(map(str, paths))}")
    return out


def _run_vision(args) -> int:
    from .vision_pretrain import VisionPretrainConfig, pretrain_vision

    folders = _trajectory_folders(args.trajectories)
    vcfg = VisionPretrainConfig(steps=args.steps, batch_size=args.batch_size, lr=args.lr, seed=args.seed, progress=not args.no_progress)
    info = pretrain_vision(_cfg(args), folders, args.out, vcfg)
    print(json.dumps({"out": args.out, "frames": info["frames"], "val_metrics": info["val_metrics"], "seconds": info["seconds"]}))
    return 0


def _run_sft(args) -> int:
    from .sft import train_sft

    cfg = _cfg(args)
    r = train_sft(cfg, args.data, args.out, stage=args.stage, init=args.init, resume=args.resume, root=args.root)
    last = r.history[-1] if r.history else {}
    print(json.dumps({"out": str(r.out_dir), "final": str(r.final) if r.final else None, "steps": r.steps, "last": last}))
    return 0


def _run_grpo(args) -> int:
    from .grpo import train_grpo

    cfg = _cfg(args)
    if args.init is None and args.resume is None:
        print("mobilevla train grpo: error: --init CKPT (the stage-2 SFT checkpoint) or --resume is required", file=sys.stderr)
        return 2
    if cfg.grpo.mode != "closed_loop" and not args.data:
        print("mobilevla train grpo: error: --data JSONL is required (offline GRPO trains on step records)", file=sys.stderr)
        return 2
    r = train_grpo(cfg, args.data, args.out, init=args.init, resume=args.resume, root=args.root)
    last = r.history[-1] if r.history else {}
    print(json.dumps({"out": str(r.out_dir), "final": str(r.final) if r.final else None, "steps": r.steps, "last": last}))
    return 0
