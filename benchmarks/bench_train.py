"""Training speed and memory.

1. SFT tokens/s of the real loop (``train_sft``: data pipeline + forward + backward + AdamW)
   against the bare forward + backward + AdamW of the same model on one pre-collated batch.
2. One whole GRPO update (5 inputs x 8 candidates) per (sampling, scoring) mode: batched
   sampling with a shared prefill per input and scoring with each prompt once per group (the
   default), down to sequential sampling and one-candidate-at-a-time scoring, as the
   authors' code does it (``--only grpo`` records this table as its own section).
3. Peak resident memory of each stage for the tiny preset (each in its own subprocess).
4. Computed full-preset (navila-8b) memory: weights, gradients, AdamW state for LoRA SFT and
   GRPO (policy + frozen reference).

    python benchmarks/bench_train.py [--quick] [--no-record] [--only sft|grpo|memory ...] [--note TEXT]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

# As in bench_model.py: on a shared CPU, spinning OpenMP workers cost 10-50x per small op.
# Set before torch loads; an explicit setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import torch  # noqa: E402


def _cfg(over=()):
    from mobilevla.config import load_config

    return load_config(overrides=["sft.progress=false", "grpo.progress=false", "sft.tensorboard=false", "grpo.tensorboard=false", *over])


def bench_sft(toy, steps: int, bf16: bool, tmp: Path) -> dict:
    from mobilevla.train.data import EncodedDataset, load_stage_records
    from mobilevla.train.loop_utils import build_optimizer
    from mobilevla.train.losses import SFTLossWeights
    from mobilevla.train.sft import sft_step_loss, train_sft
    from mobilevla.train.toydata import corpus

    tag = "bf16" if bf16 else "fp32"
    cfg = _cfg([f"sft.max_steps={steps}", "sft.batch_size=8", f"sft.log_every={steps // 2}", "sft.save_every=100000", f"sft.bf16={str(bf16).lower()}"])
    r = train_sft(cfg, [toy["step"]], tmp / f"sft-{tag}", stage="action", corpus=corpus(), write_final=False)
    loop_tps = r.history[-1]["tokens_per_s"]  # second half of the run (first half includes warm-up)
    pol = r.policy
    ds = EncodedDataset(load_stage_records([toy["step"]], "action_sft"), pol.processor)
    batch = ds.batch(list(range(8)))
    ntok = int(batch["attention_mask"].sum())
    opt = build_optimizer(pol.named_parameters(), 1e-5, 0.01)
    w = SFTLossWeights()
    ctx = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if bf16 else (lambda: torch.autocast("cpu", enabled=False))
    for i in range(steps // 2 + 2):
        if i == 2:
            t0 = time.perf_counter()
        with ctx():
            out = pol(batch, run_decoder=True)
            loss, _ = sft_step_loss(out, batch, w, True)
        loss.backward()
        opt.step()
        opt.zero_grad(set_to_none=True)
    bare_tps = ntok * (steps // 2) / (time.perf_counter() - t0)
    return {"precision": tag, "loop_tokens_per_s": loop_tps, "bare_tokens_per_s": bare_tps, "overhead": 1 - loop_tps / bare_tps}


# (sampling, scoring) per GRPO row: sampling as generate_candidates takes it, scoring as train.scoring
GRPO_MODES = {
    "shared/shared": (dict(batched=True, shared_prefill=True), "shared"),
    "shared/repeated": (dict(batched=True, shared_prefill=True), "repeated"),
    "repeated/repeated": (dict(batched=True, shared_prefill=False), "repeated"),
    "sequential/repeated": (dict(batched=False), "repeated"),
    "sequential/sequential": (dict(batched=False), "sequential"),
}
GRPO_LABELS = {
    "shared/shared": "batched, shared prefill | shared prompt (default)",
    "shared/repeated": "batched, shared prefill | prompts repeated N times",
    "repeated/repeated": "batched, prompts repeated N times | prompts repeated N times",
    "sequential/repeated": "sequential | prompts repeated N times",
    "sequential/sequential": "sequential | one candidate at a time (authors')",
}


def bench_grpo(toy, init, reps: int, compiled: bool = False) -> dict:
    """Whole GRPO updates (sampling, rewards, pi_ref scoring, forward + backward, AdamW) per
    (sampling, scoring) mode; best of ``reps`` per mode, modes interleaved."""
    from mobilevla.model import MobileVLAPolicy
    from mobilevla.model.fastpath import configure_fast_path
    from mobilevla.train.data import EncodedDataset, load_stage_records
    from mobilevla.train.grpo import frozen_reference, reward_config
    from mobilevla.train.grpo_math import group_advantages
    from mobilevla.train.loop_utils import build_optimizer
    from mobilevla.train.rollout import make_rollout
    from mobilevla.train.scoring import Sequences, grpo_update
    from mobilevla.train.sft import make_accelerator

    cfg = _cfg()
    g = cfg.grpo
    pol = MobileVLAPolicy.from_pretrained(init)
    pol.set_stage("grpo")
    ref = frozen_reference(pol)
    ds = EncodedDataset(load_stage_records([toy["step"]], "grpo"), pol.processor, with_target=False)
    exs = [ds[i] for i in range(g.inputs_per_update)]
    acc = make_accelerator(False)
    params = [p for p in pol.parameters() if p.requires_grad]
    start = {k: v.clone() for k, v in pol.state_dict().items()}
    rc = reward_config(g)
    res: dict = {}
    modes = list(GRPO_MODES) + (["shared/shared+compiled"] if compiled else [])
    timings: dict[str, dict] = {}
    for mode in modes * reps:
        sampling, scoring = GRPO_MODES[mode.removesuffix("+compiled")]
        pol.load_state_dict(start)  # every run updates the same policy: same candidates per sampling mode
        opt = build_optimizer(pol.named_parameters(), g.lr, 0.0)
        configure_fast_path(pol.lm, compile=mode.endswith("+compiled"))
        t0 = time.perf_counter()
        r = make_rollout(pol, exs, rc, g.num_generations, max_new_tokens=g.max_new_tokens, generator=torch.Generator().manual_seed(0), **sampling)
        t1 = time.perf_counter()
        configure_fast_path(pol.lm, compile=False)
        adv, _ = group_advantages(r.rewards, g.num_generations)
        seqs = Sequences(r.examples, r.completion_ids, r.completion_mask, r.reasoning_mask, group_size=g.num_generations)
        grpo_update(pol, ref, seqs, adv, g, opt, acc, params, scoring=scoring)
        t2 = time.perf_counter()
        best = res.get(mode)
        if best is None or t2 - t0 < best["update_s"]:
            res[mode] = {"sample_s": t1 - t0, "score_s": t2 - t1, "update_s": t2 - t0, "new_tokens": int(r.completion_mask.sum())}
            timings[mode] = r.timing_ms
    base = res["sequential/sequential"]["update_s"]
    prev = res["shared/repeated"]["update_s"]
    for mode in modes:
        res[mode]["speedup"] = base / res[mode]["update_s"]
        res[mode]["speedup_prev"] = prev / res[mode]["update_s"]
    res["timing_ms"] = timings
    res["modes"] = modes
    return res


def grpo_table(grpo: dict) -> list[str]:
    lines = ["### One GRPO update (5 inputs x 8 candidates, max 64 new tokens)", "",
             "| sampling | teacher-forced scoring | sampling s | scoring + backward + AdamW s | whole update s | new tokens "
             "| speed-up vs sequential, one at a time | vs shared prefill, repeated prompts |",
             "|---|---|---|---|---|---|---|---|"]
    for mode in grpo["modes"]:
        r = grpo[mode]
        label = GRPO_LABELS.get(mode, "batched, shared prefill, compiled decode step (compilation excluded) | shared prompt")
        lines.append(f"| {label} | {r['sample_s']:.2f} | {r['score_s']:.2f} | {r['update_s']:.2f} | {r['new_tokens']} | "
                     f"{r['speedup']:.1f}x | {r['speedup_prev']:.1f}x |")
    lines += ["", "The whole update is sampling, rewards, pi_ref's scoring pass, the policy's forward and backward and one AdamW step. "
              "Same generator seed in every mode; the scoring modes give the same log-probabilities and gradients up to float "
              "rounding (tests/test_grpo_scoring.py). Every run starts from the same weights and optimizer "
              "state; shared prefill and repeated prompts draw the same candidates, sequential sampling draws its random numbers "
              "in another order (other candidates, other token counts). Best of the repetitions per mode."]
    return lines


STAGE_SNIPPET = r"""
import sys, json, torch
sys.path.insert(0, {bench!r})
from bench_train import _cfg
from pathlib import Path
stage, toy, init, out = sys.argv[1:5]
toy = json.loads(toy)
if stage in ("sft-long", "sft-action"):
    from mobilevla.train.sft import train_sft
    s = stage.split("-")[1]
    train_sft(_cfg(["sft.max_steps=4", "sft.batch_size=8", "sft.save_every=100000"]), [toy["long" if s == "long" else "step"]], out, stage=s, init=init, write_final=False)
else:
    from mobilevla.train.grpo import train_grpo
    train_grpo(_cfg(["grpo.steps=1", "grpo.save_every=0", f"grpo.objective={{stage}}"]), [toy["step"]], out, init=init, write_final=False)
hwm = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmHWM"))  # kB, reset at exec
print(json.dumps({{"maxrss_mb": hwm / 1024}}))
"""


def bench_memory(toy, init, tmp: Path) -> dict:
    code = STAGE_SNIPPET.format(bench=str(Path(__file__).resolve().parent))
    out = {}
    for stage in ("sft-long", "sft-action", "grpo", "ppo", "reward_sft"):
        p = subprocess.run([sys.executable, "-c", code, stage, json.dumps({k: str(v) for k, v in toy.items()}), str(init), str(tmp / f"mem-{stage}")], capture_output=True, text=True)
        if p.returncode != 0:
            raise RuntimeError(f"memory run {stage} failed:\n{p.stderr[-2000:]}")
        out[stage] = json.loads(p.stdout.strip().splitlines()[-1])["maxrss_mb"]
    return out


def full_preset_memory() -> list[tuple[str, float]]:
    """GiB for navila-8b (LLaMA-3-8B shapes from the preset), computed, activations excluded."""
    from mobilevla.config import load_config

    m = load_config(preset="navila-8b").model
    d, L, ff, V, r = m.hidden_size, m.num_layers, m.intermediate_size, m.vocab_size, m.lora.r
    kv = d // m.num_heads * (m.num_kv_heads or 8)  # LLaMA-3-8B: 8 KV heads
    base = L * (2 * d * d + 2 * d * kv + 3 * d * ff + 2 * d) + 2 * V * d + d
    shapes = {"q_proj": (d, d), "k_proj": (d, kv), "v_proj": (d, kv), "o_proj": (d, d), "gate_proj": (d, ff), "up_proj": (d, ff), "down_proj": (ff, d)}
    lora = L * sum(r * (i + o) for n, (i, o) in shapes.items() if n in m.lora.target_modules)
    decoder = 2 * d + 4 * d * d + 4 * d + (d * d + d + d * 3 + 3) + (d * d + d + d * 11 + 11)  # queries, attention, two heads
    projector = 2 * (1152 * 4 * d + d * d)  # NaVILA-style 2-layer MLP for RGB (+ depth/point MLPs, similar)
    G = 1024**3
    frozen_w = base * 2 / G  # bf16
    tr = lora + projector
    sft_tr = tr + decoder
    rows = [
        ("backbone weights, bf16 (frozen)", frozen_w),
        (f"trainable params (LoRA r{r} {lora / 1e6:.1f}M + projectors {projector / 1e6:.1f}M + decoder {decoder / 1e6:.1f}M), fp32", sft_tr * 4 / G),
        ("LoRA SFT: gradients fp32", sft_tr * 4 / G),
        ("LoRA SFT: AdamW state (m, v) fp32", sft_tr * 8 / G),
        ("LoRA SFT total (without activations, encoders)", frozen_w + sft_tr * 16 / G),
        ("GRPO: policy (frozen base + trainable, decoder frozen) + grads + AdamW", frozen_w + tr * 16 / G + decoder * 4 / G),
        ("GRPO: frozen reference (a full copy, as implemented)", frozen_w + (tr + decoder) * 4 / G),
        ("GRPO total (without activations, KV cache, encoders)", 2 * frozen_w + tr * 20 / G + decoder * 8 / G),
    ]
    return rows


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--quick", action="store_true", help="fewer steps (noisier)")
    ap.add_argument("--no-record", action="store_true", help="print only; do not write benchmarks/RESULTS.md")
    ap.add_argument("--compile", action="store_true", help="GRPO: add a row with the compiled decode step (compiles once, tens of seconds)")
    ap.add_argument("--only", choices=["sft", "grpo", "memory"], action="append", help="run only these parts (repeatable); default all")
    ap.add_argument("--note", default="", help="a sentence recorded under the tables (e.g. how the machine was loaded)")
    args = ap.parse_args()
    parts = set(args.only or ["sft", "grpo", "memory"])
    if parts not in ({"sft", "grpo", "memory"}, {"grpo"}) and not args.no_record:
        ap.error("only the whole benchmark or --only grpo (its own section) is recorded; add --no-record")
    from mobilevla.train.sft import train_sft
    from mobilevla.train.toydata import corpus, make_toy_dataset

    steps = 10 if args.quick else 30
    tmp = Path(tempfile.mkdtemp(prefix="bench_train."))
    toy = make_toy_dataset(tmp / "toy", per_family=4, image_size=64)
    lines: list[str] = []
    if "sft" in parts:
        sft = [bench_sft(toy, steps, bf16, tmp) for bf16 in (False, True)]
        lines += ["### SFT throughput (tiny preset, batch 8, stage 2 with the decoder)", "",
                  "| precision | loop tokens/s (data + fwd + bwd + AdamW) | bare fwd + bwd + AdamW tokens/s | data-pipeline cost |", "|---|---|---|---|"]
        for s in sft:
            lines.append(f"| {s['precision']} | {s['loop_tokens_per_s']:.0f} | {s['bare_tokens_per_s']:.0f} | {100 * s['overhead']:.0f}% |")
    if parts & {"grpo", "memory"}:
        # a briefly trained policy, so GRPO candidates have realistic lengths
        cfg = _cfg(["sft.max_steps=40", "sft.batch_size=8", "sft.lr=2e-3", "sft.save_every=100000"])
        init = train_sft(cfg, [toy["step"]], tmp / "init", stage="action", corpus=corpus()).final
    if "grpo" in parts:
        grpo = bench_grpo(toy, init, reps=1 if args.quick else 2, compiled=args.compile)
        lines += ["" if lines else "", *grpo_table(grpo)]
    if "memory" in parts:
        mem = bench_memory(toy, init, tmp)
        lines += ["", "### Peak resident memory per stage (tiny preset, CPU, whole process incl. Python/torch)", "",
                  "| stage | peak RSS MB |", "|---|---|"]
        lines += [f"| {k} | {v:.0f} |" for k, v in mem.items()]
        full = full_preset_memory()
        lines += ["", "### navila-8b, computed (GiB; activations, KV cache and frozen encoders not included)", "", "| item | GiB |", "|---|---|"]
        lines += [f"| {k} | {v:.1f} |" for k, v in full]
    body = "\n".join(lines) + "\n\nThe machine is shared during development: numbers are noisy; each table compares side by side in one run."
    if args.note:
        body += " " + args.note
    print(body)
    if not args.no_record:
        from _results import record

        cmd = "python benchmarks/bench_train.py" + (" --quick" if args.quick else "") + (" --only grpo" if parts == {"grpo"} else "")
        record("train" if parts != {"grpo"} else "train: GRPO update", cmd, body)


if __name__ == "__main__":
    main()
