"""Decision latency of the tiny policy (prefill + ~40 reasoning tokens + action decoding) on
CPU threads, side by side with plain Hugging Face ``model.generate`` on the same model; peak
inference memory of the tiny preset; and a computed memory table for the full preset (bf16).

    python benchmarks/bench_model.py [--threads 2] [--reps 15] [--tokens 40] [--no-record]
                                     [--preset tiny|small] [--set model.num_layers=4 ...]

Both paths produce exactly ``--tokens`` new tokens (the random-init model is not asked to stop),
greedy. "decision" = encode observations + prefill + generation + decoder; the HF baseline
decision also needs the hidden states of the generated tokens for the decoder, which plain
``generate`` does not return, so it runs one more full forward pass for them.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import sys
import time
from pathlib import Path

# On a shared CPU, spinning OpenMP workers cost 10-50x per small op; passive waiting is what a
# robot-side deployment should use too. Set before torch loads; an explicit setting wins.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))


class _NeverStop:
    """A stop spec that never fires, so every row generates exactly max_new_tokens."""

    def __init__(self, real):
        self.single, self.eos, self.seqs, self.tok = -1, -1, [], real.tok
        self.reasoning_mask = real.reasoning_mask
        self.think, self.end_think = real.think, real.end_think

    def hit(self, rows, last):
        return torch.zeros_like(last, dtype=torch.bool)


def _obs(seed):
    from mobilevla.types import Observation

    r = np.random.default_rng(seed)
    return Observation(
        rgb=r.integers(0, 255, (2, 64, 64, 3), dtype=np.uint8),
        depth=(r.random((2, 64, 64)) * 5).astype(np.float32),
        points=r.normal(size=(2048, 3)).astype(np.float32),
    )


INSTR = [
    "Walk to the chair next to the sofa and stop.",
    "Turn left at the door, then go straight into the kitchen.",
    "Approach the table slowly.",
    "Go through the gate and stop behind it.",
    "Crawl under the bar ahead.",
    "Find the red ball and carry it to the tray.",
    "Move forward past the bed, then turn right.",
    "Stop next to the cabinet.",
]


def _median_ms(fn, reps):
    fn()  # warm-up
    ts = []
    for _ in range(reps):
        t = time.perf_counter()
        fn()
        ts.append((time.perf_counter() - t) * 1e3)
    return statistics.median(ts), min(ts)


VARIANTS = [  # fast-path options per row of the table (generate(..., fast_compile=, fast_dtype=))
    ("eager fp32 (default)", {}),
    ("compiled fp32", {"fast_compile": True}),
    ("eager bf16", {"fast_dtype": torch.bfloat16}),
    ("compiled bf16", {"fast_compile": True, "fast_dtype": torch.bfloat16}),
]


def bench_latency(pol, B, tokens, reps, variants):
    from mobilevla.model.generation import generate

    p = pol.processor
    batch = p.collate([p.encode(_obs(i), INSTR[i % len(INSTR)]) for i in range(B)], padding_side="left")
    never = _NeverStop(pol.stop)
    slots = batch["token_type"] > 0
    am = batch["attention_mask"]
    res = {}

    with torch.inference_mode():
        emb0 = pol.embed_inputs(batch)

    def ours(kw):
        @torch.inference_mode()
        def ours_generate():
            return generate(pol.lm, pol.tokenizer, emb0, am, slots, max_new_tokens=tokens, stop=never, **kw)

        @torch.inference_mode()
        def ours_decision():
            emb = pol.embed_inputs(batch)
            g = generate(pol.lm, pol.tokenizer, emb, am, slots, max_new_tokens=tokens, stop=never, **kw)
            assert g.sequences.shape[1] == tokens
            g.reasoning_mask[:] = g.token_mask  # decode over all generated states (worst case)
            pol.decode_actions(g)

        return ours_generate, ours_decision

    @torch.inference_mode()
    def hf_generate():
        out = pol.lm.generate(inputs_embeds=emb0, attention_mask=am, max_new_tokens=tokens, min_new_tokens=tokens,
                              do_sample=False, pad_token_id=pol.processor.pad_id)
        assert out.shape[1] == tokens
        return out

    @torch.inference_mode()
    def hf_decision():
        emb = pol.embed_inputs(batch)
        out = pol.lm.generate(inputs_embeds=emb, attention_mask=am, max_new_tokens=tokens, min_new_tokens=tokens,
                              do_sample=False, pad_token_id=pol.processor.pad_id)
        full = torch.cat([emb, pol.lm.get_input_embeddings()(out)], 1)
        fam = torch.cat([am, torch.ones_like(out)], 1)
        hs = pol.lm.model(inputs_embeds=full, attention_mask=fam).last_hidden_state  # the second pass
        L = emb.shape[1]
        h_obs = hs[:, :L][slots].view(B, -1, hs.shape[-1])
        ones = torch.ones(B, hs.shape[1] - L, dtype=torch.bool)
        pol.decoder(h_obs, torch.ones(h_obs.shape[:2], dtype=torch.bool), hs[:, L:], ones)

    res["hf_generate"] = _median_ms(hf_generate, reps)
    res["hf_decision"] = _median_ms(hf_decision, reps)
    hf_ids = hf_generate()
    ref = None
    for name, kw in variants:
        gen_fn, dec_fn = ours(kw)
        t = time.perf_counter()
        g = gen_fn()  # first call: includes compilation for the compiled variants
        first = time.perf_counter() - t
        if ref is None:
            ref = g
        r = {"generate": _median_ms(gen_fn, reps), "decision": _median_ms(dec_fn, reps), "first_call_s": first}
        same = (g.sequences == ref.sequences)
        r["rows_equal_ref"] = int(same.all(-1).sum())
        r["token_agreement_ref"] = float(same.float().mean())
        # tokens before the first disagreement with the default path, averaged over rows
        first_diff = torch.where(same.all(-1), torch.full((B,), tokens), (~same).float().argmax(-1))
        r["prefix_ref"] = float(first_diff.float().mean())
        r["rows_equal_hf"] = int((g.sequences == hf_ids).all(-1).sum())
        r["max_abs_hidden_ref"] = float((g.hidden.float() - ref.hidden.float()).abs().max())
        res[name] = r
    return res, int(batch["input_ids"].shape[1])


def full_preset_memory():
    """Computed memory of the navila-8b preset in bf16 (GiB). Method in the returned notes."""
    from mobilevla.config import load_config
    from mobilevla.model.encoders import PointGroupEncoder

    m = load_config("navila-8b").model
    d, L, dff, V = m.hidden_size, m.num_layers, m.intermediate_size, m.vocab_size
    kvh, hd = m.num_kv_heads, m.hidden_size // m.num_heads
    n_llm = V * d * 2 + L * (d * d * 2 + 2 * d * kvh * hd + 3 * d * dff + 2 * d) + d  # embed + lm_head + layers
    n_siglip, d_sig = 428_225_600, 1152  # siglip-so400m-patch14-384 (NaVILA's vision tower)
    n_da, d_da = 335_315_649, 1024  # Depth-Anything-V2-Large (Small: 24.8M)
    n_pt = sum(p.numel() for p in PointGroupEncoder(m.point_channels, m.point_tokens, 256, 4, 8).parameters())
    n_proj = (4 * d_sig * 2 + 4 * d_sig * d + d + d * d + d) + 2 * (d_da * d + d + d * d + d)  # rgb (navila) + depth + point (approx.)
    hh = m.decoder.head_hidden or d
    n_dec = 2 * d + 4 * d * d + 4 * d + 2 * d + (d * hh + hh + hh * 3 + 3) + (d * hh + hh + hh * 11 + 11)
    per_layer_lora = m.lora.r * ((d + d) + 2 * (d + kvh * hd) + (d + d) + 2 * (d + dff) + (dff + d))
    n_lora = L * per_layer_lora
    ctx_obs = m.rgb_frames * m.rgb_tokens + m.depth_tokens + m.point_tokens
    ctx = m.max_seq_len
    kv_per_tok = 2 * L * kvh * hd * 2  # K and V, bf16
    G = 2**30
    bf = 2
    rows = [
        ("LLaMA-3-8B backbone weights", n_llm * bf),
        ("SigLIP so400m (frozen)", n_siglip * bf),
        ("Depth Anything V2 Large (frozen)", n_da * bf),
        ("point transformer (built-in)", n_pt * bf),
        ("projectors", n_proj * bf),
        ("action decoder", n_dec * bf),
        ("LoRA r16 on q,k,v,o,gate,up,down (bf16)", n_lora * bf),
        (f"KV cache, one sequence of {ctx} tokens", ctx * kv_per_tok),
        (f"KV cache, GRPO group of 8 x {ctx}", 8 * ctx * kv_per_tok),
        (f"prefill activations (peak, {ctx} tokens: MLP 3 x d_ff + attention)", ctx * (3 * dff + 4 * d) * bf),
        ("LoRA training state (fp32 master + grad + 2 Adam moments)", n_lora * 16),
        ("SFT activations, batch 4 x 2048 tokens, gradient checkpointing (layer inputs + one layer)", 4 * 2048 * (L * d * bf + (10 * d + 4 * dff) * bf)),
        ("SFT activations, same, no checkpointing", 4 * 2048 * L * (10 * d + 4 * dff) * bf),
    ]
    weights = sum(v for k, v in rows[:7])
    infer = weights + rows[7][1] + rows[9][1]
    notes = (
        f"Parameters counted from the navila-8b config (d={d}, {L} layers, d_ff={dff}, vocab {V}, {kvh} KV heads of {hd}); "
        f"observation tokens per decision: {ctx_obs} ({m.rgb_frames} frames x {m.rgb_tokens} + {m.depth_tokens} + {m.point_tokens}); "
        f"KV cache = 2 (K,V) x {L} layers x {kvh} heads x {hd} x 2 bytes = {kv_per_tok // 1024} KiB per token. "
        "Activations: per token per layer about (10 d + 4 d_ff) bf16 values are kept for backward "
        "(attention through SDPA/flash, so no L^2 term). Estimates, +-20%; CUDA context and allocator slack (1-2 GiB) not included."
    )
    return rows, weights, infer, notes, G


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--reps", type=int, default=15)
    ap.add_argument("--tokens", type=int, default=40)
    ap.add_argument("--no-record", action="store_true")
    ap.add_argument("--no-compile", action="store_true", help="skip the torch.compile rows (each compiles for tens of seconds)")
    ap.add_argument("--preset", default="tiny", help="config preset (default tiny)")
    ap.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help="config override (repeatable)")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    from mobilevla.config import load_config
    from mobilevla.model import MobileVLAPolicy

    load0 = os.getloadavg()[0]
    rss0 = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    pol = MobileVLAPolicy.build(load_config(a.preset, overrides=a.set))
    pol.set_stage("inference")
    pol.eval()
    n_params = sum(p.numel() for p in pol.parameters())
    variants = VARIANTS if not a.no_compile else [v for v in VARIANTS if "compile" not in v[0]]
    lines = [
        f"Preset `{a.preset}`{' with ' + ' '.join(a.set) if a.set else ''} ({n_params / 1e6:.2f}M parameters, random init), fp32 weights unless the path says bf16, {a.threads} threads, greedy, "
        f"{a.tokens} new tokens per row, median (min) of {a.reps} runs in ms. The machine is shared: load average "
        f"{load0:.2f} at start; numbers move with other jobs.",
        "",
        "| batch | prompt tokens | path | generate | vs HF generate | decision | vs HF decision (+2nd pass) | decisions/s | first call s (compile) | rows = default path | rows = HF | token agreement with default |",
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    cpu0, wall0 = time.process_time(), time.perf_counter()
    for B in (1, 8):
        r, L = bench_latency(pol, B, a.tokens, a.reps, variants)
        hg, hd = r["hf_generate"], r["hf_decision"]
        lines.append(f"| {B} | {L} | HF `generate` | {hg[0]:.1f} ({hg[1]:.1f}) | 1.0x | {hd[0]:.1f} ({hd[1]:.1f}) | 1.0x | {1000 * B / hd[0]:.1f} | | | | |")
        print(lines[-1], flush=True)
        for name, _ in variants:
            v = r[name]
            og, od = v["generate"], v["decision"]
            lines.append(
                f"| {B} | {L} | ours, {name} | {og[0]:.1f} ({og[1]:.1f}) | {hg[0] / og[0]:.1f}x | {od[0]:.1f} ({od[1]:.1f}) | {hd[0] / od[0]:.1f}x | "
                f"{1000 * B / od[0]:.1f} | {v['first_call_s']:.1f} | {v['rows_equal_ref']}/{B} | {v['rows_equal_hf']}/{B} | "
                f"{100 * v['token_agreement_ref']:.0f}% (first {v['prefix_ref']:.0f} tokens equal; max abs state diff {v['max_abs_hidden_ref']:.1e}) |"
            )
            print(lines[-1], flush=True)
    share = (time.process_time() - cpu0) / (time.perf_counter() - wall0)
    lines.insert(1, f"CPU time this process got during the latency runs: {share:.2f} cores on average (of {a.threads} "
                    "threads asked for; below 1 means other jobs held the cores, and every number above is slower by about that factor).")
    # one act() per fast-path setting for the timing breakdown
    from mobilevla.model.fastpath import configure_fast_path

    lines.append("")
    for name, kw in variants:
        configure_fast_path(pol.lm, compile=kw.get("fast_compile", False), dtype=kw.get("fast_dtype", torch.float32))
        pol.act(_obs(0), INSTR[0], max_new_tokens=a.tokens)  # warm-up
        outs = [pol.act(_obs(0), INSTR[0], max_new_tokens=a.tokens) for _ in range(3)]
        out = min(outs, key=lambda o: o.timing_ms["total"])
        lines.append(f"`act()` timing breakdown, {name} (batch 1, stops at </answer> or the token limit; best of 3; ms): "
                     + ", ".join(f"{k} {v:.1f}" for k, v in out.timing_ms.items()))
        lines.append("")
    configure_fast_path(pol.lm, compile=False, dtype=torch.float32)
    rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    lines += [
        f"Peak memory of the `{a.preset}` preset in inference: process peak RSS {rss:.0f} MiB (of which {rss0:.0f} MiB before "
        f"building the policy: Python, torch, transformers); weights {n_params * 4 / 2**20:.1f} MiB fp32; "
        f"KV cache {2 * pol.cfg.model.num_layers * pol.cfg.model.hidden_size * 4 * pol.cfg.model.max_seq_len / 2**20:.1f} MiB per sequence at max_seq_len={pol.cfg.model.max_seq_len}.",
        "",
    ]
    rows, weights, infer, notes, G = full_preset_memory()
    lines += ["### Full preset (navila-8b) memory, bf16, computed", "", "| item | GiB |", "|---|---|"]
    lines += [f"| {k} | {v / G:.2f} |" for k, v in rows]
    sft = weights + rows[10][1] + rows[11][1]
    sft_nockpt = weights + rows[10][1] + rows[12][1]
    grpo = weights + rows[10][1] + rows[8][1] + rows[11][1]

    def gpu(b):  # smallest common card with 2 GiB of slack
        for gb, name in ((24, "24 GB (RTX 4090, L4)"), (48, "48 GB (A6000, L40S)"), (80, "80 GB (A100/H100)"), (96, "96 GB (H20)"), (141, "141 GB (H200)")):
            if b / G + 2 <= gb * 1e9 / G:
                return name
        return "more than one GPU"

    lines += [
        f"| **inference total** (weights + KV cache + prefill activations, one robot) | **{infer / G:.1f}** -> {gpu(infer)} |",
        f"| **LoRA SFT, batch 4 x 2048, gradient checkpointing** | **{sft / G:.1f}** -> {gpu(sft)} |",
        f"| **LoRA SFT, same, no checkpointing** | **{sft_nockpt / G:.1f}** -> {gpu(sft_nockpt)} |",
        f"| **GRPO** (policy + 8-sample KV cache + checkpointed update; the frozen reference shares the base via adapter toggling) | **{grpo / G:.1f}** -> {gpu(grpo)} |",
        "",
        f"Method: {notes}",
    ]
    body = "\n".join(lines)
    print(body)
    if not a.no_record:
        from _results import record

        extra = (f" --preset {a.preset}" if a.preset != "tiny" else "") + "".join(f" --set {o}" for o in a.set)
        extra += " --no-compile" if a.no_compile else ""
        name = "model: decision latency and memory" + (f" ({extra.strip()})" if extra else "")
        record(name, f"python benchmarks/bench_model.py --threads {a.threads} --reps {a.reps} --tokens {a.tokens}{extra}", body)


if __name__ == "__main__":
    main()
