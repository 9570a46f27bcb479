"""A random update of the same size as a trained one: is it the direction that matters, or the move?

    python tools/random_update.py START TRAINED OUT [--seed K] [--reverse]

``START`` and ``TRAINED`` are checkpoints of the same architecture (e.g. an SFT checkpoint and the
policy a GRPO run made from it). For every tensor the run changed, delta = TRAINED - START; OUT is
START plus a random tensor of the same shape and the same Frobenius norm as delta (Gaussian,
rescaled; seeded). Tensors the run left alone stay as they are. OUT is a loadable checkpoint
(``MobileVLAPolicy.save_pretrained``), so it is scored like any other (``scripts/seed_study.py``).
``--reverse``: OUT is START - delta instead, the trained move turned back (no randomness).
Prints how many tensors were moved and the total norm of the move.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

from mobilevla.model import MobileVLAPolicy


def _move(start: dict[str, torch.Tensor], trained: dict[str, torch.Tensor], step) -> tuple[dict[str, torch.Tensor], list[str]]:
    """(START with ``step(start_tensor, trained_tensor)`` (cast back to the tensor's dtype) in every
    tensor the run changed, their names)."""
    if set(start) != set(trained):
        raise ValueError(f"the two checkpoints hold different tensors: {sorted(set(start) ^ set(trained))[:5]}")
    out, moved = {}, []
    for k in sorted(start):
        a, b = start[k], trained[k]
        if a.shape != b.shape:
            raise ValueError(f"tensor {k!r}: shape {tuple(a.shape)} against {tuple(b.shape)}")
        if not a.is_floating_point() or torch.equal(a, b):
            out[k] = a.clone()
            continue
        out[k] = step(a, b).to(a.dtype)
        moved.append(k)
    return out, moved


def random_update(start: dict[str, torch.Tensor], trained: dict[str, torch.Tensor], seed: int) -> tuple[dict[str, torch.Tensor], list[str]]:
    """(START + a random move per changed tensor with the norm of TRAINED - START, the changed names)."""
    gen = torch.Generator().manual_seed(seed)

    def step(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
        delta = (b - a).double()
        noise = torch.randn(a.shape, generator=gen, dtype=torch.float64)
        return a.double() + noise * (delta.norm() / noise.norm())

    return _move(start, trained, step)


def reversed_update(start: dict[str, torch.Tensor], trained: dict[str, torch.Tensor]) -> tuple[dict[str, torch.Tensor], list[str]]:
    """(START - (TRAINED - START) per changed tensor, the changed names)."""
    return _move(start, trained, lambda a, b: 2 * a.double() - b.double())


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python tools/random_update.py", description=__doc__.split("\n\n")[0])
    ap.add_argument("start")
    ap.add_argument("trained")
    ap.add_argument("out")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--reverse", action="store_true", help="START minus the trained move, instead of a random one")
    args = ap.parse_args(argv)
    start, trained = MobileVLAPolicy.from_pretrained(args.start), MobileVLAPolicy.from_pretrained(args.trained)
    sa, sb = start.state_dict(), trained.state_dict()
    new, moved = reversed_update(sa, sb) if args.reverse else random_update(sa, sb, args.seed)
    # the norm of the trained move, before loading: state_dict() shares the parameters' storage
    total = sum(float((sb[k].double() - sa[k].double()).norm() ** 2) for k in moved) ** 0.5
    start.load_state_dict(new)
    role = "reversed update" if args.reverse else "random update"
    start.save_pretrained(Path(args.out), metadata={"role": role, "start": args.start, "trained": args.trained, "seed": args.seed})
    how = "against the trained direction" if args.reverse else "by a random direction"
    print(f"moved {len(moved)} of {len(sa)} tensors {how}, total norm {total:.4g} (that of {args.trained}'s move); wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
