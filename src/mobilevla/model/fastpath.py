"""A lean inference path for Llama-architecture backbones (the tiny preset on a CPU).

Same weights and the same math as ``LlamaModel`` (RMSNorm, rotary embeddings from the model's
own ``rotary_emb``, grouped-query attention, SwiGLU MLP), but with a preallocated static KV
cache and none of the per-call mask/cache bookkeeping, which dominates the per-token cost of a
small model. Used only when the backbone is a plain ``LlamaForCausalLM`` (no peft adapters, no
rope variants it cannot express); ``tests/test_model_generation.py`` checks it against the
Hugging Face forward.

Two options, both off by default (``configure_fast_path`` or ``generate(..., fast_compile=,
fast_dtype=)``; environment: ``MOBILEVLA_FAST_COMPILE=1``, ``MOBILEVLA_FAST_DTYPE=bfloat16``):

* ``compile``: the one-token decode step (embedding, all layers, final norm, ``lm_head``) runs
  as one ``torch.compile`` (inductor) graph with static shapes: the cache length is rounded up
  to a multiple of ``CACHE_BUCKET`` and the step attends over the whole cache with a mask, the
  new token's own key/value merged in exactly (the cache is written outside the graph, so the
  graph mutates nothing). One compilation per (batch, cache bucket, dtype), tens of seconds
  cold, a few seconds from inductor's on-disk cache; any failure falls back to the eager step
  for that model, with a warning.
* ``dtype=torch.bfloat16``: weights, KV cache and activations in bf16 (inputs and returned
  states stay in the caller's dtype). Halves the weight bytes streamed per token; not
  bit-equal to fp32 (the benchmark reports the greedy token agreement). Never use it where
  log-probs must match teacher forcing (GRPO sampling).

And one on by default: ``decode_threads`` (``configure_fast_path(decode_threads=)``,
``MOBILEVLA_DECODE_THREADS``): the one-token steps of a single CPU row run on 1 intra-op thread
(``decode_threads``), because for a small model the OpenMP wake-ups cost more than a second
thread saves; the prefill keeps them all. Results are the same either way.
"""

from __future__ import annotations

import contextlib
import os
import warnings

import torch
import torch.nn.functional as F

CACHE_BUCKET = 128  # static cache lengths for the compiled step: multiples of this
_OPTS_ATTR = "_mobilevla_fast_opts"


def supports_fast_path(base) -> bool:
    cfg = getattr(base, "config", None)
    if cfg is None or getattr(cfg, "model_type", None) != "llama":
        return False
    if any("lora_" in n for n, _ in base.named_parameters()):
        return False
    if sum(p.numel() for p in base.parameters()) > 300_000_000:
        return False  # large models: the HF path (its fused kernels, no duplicated fused weights)
    if getattr(cfg, "attention_bias", False) or getattr(cfg, "mlp_bias", False) or getattr(cfg, "hidden_act", "silu") != "silu":
        return False
    head = base.get_output_embeddings() if hasattr(base, "get_output_embeddings") else None
    if head is None or getattr(head, "bias", None) is not None:
        return False
    return True


def configure_fast_path(lm, *, compile: bool | None = None, dtype: torch.dtype | str | None = None,
                        decode_threads: int | None = None) -> dict:
    """Set the fast-path options of ``lm`` (a causal LM or its peft wrapper); ``None`` keeps
    the current value. ``decode_threads``: intra-op threads for the one-token steps (0: leave
    torch's setting; default auto: 1 for a single CPU row, see ``decode_threads``). Returns the
    options now in force."""
    base = lm.get_base_model() if hasattr(lm, "get_base_model") else lm
    opts = dict(getattr(base, _OPTS_ATTR, {}))
    if compile is not None:
        opts["compile"] = bool(compile)
    if dtype is not None:
        opts["dtype"] = _as_dtype(dtype)
    if decode_threads is not None:
        if int(decode_threads) < 0:
            raise ValueError(f"decode_threads must be >= 0, got {decode_threads}")
        opts["decode_threads"] = int(decode_threads)
    object.__setattr__(base, _OPTS_ATTR, opts)
    return fast_path_options(base)


def fast_path_options(base) -> dict:
    """``{"compile": bool, "dtype": torch.dtype | None}``: the model's options, else the
    environment's (``MOBILEVLA_FAST_COMPILE``, ``MOBILEVLA_FAST_DTYPE``), else off."""
    opts = getattr(base, _OPTS_ATTR, {})
    comp = opts.get("compile")
    if comp is None:
        comp = os.environ.get("MOBILEVLA_FAST_COMPILE", "0").strip().lower() in ("1", "true", "yes", "on")
    dt = opts.get("dtype")
    if dt is None and os.environ.get("MOBILEVLA_FAST_DTYPE"):
        dt = _as_dtype(os.environ["MOBILEVLA_FAST_DTYPE"])
    nt = opts.get("decode_threads")
    if nt is None and os.environ.get("MOBILEVLA_DECODE_THREADS", "").strip():
        nt = int(os.environ["MOBILEVLA_DECODE_THREADS"])
    return {"compile": comp, "dtype": dt, "decode_threads": nt}


@contextlib.contextmanager
def decode_threads(fast: "FastLlama | None", rows: int):
    """Run the one-token steps of a fast-path generation with fewer intra-op threads.

    A decode step of a small model is dozens of tiny kernels (a 128 x 344 GEMV is ~10 us of
    work), and waking a second OpenMP thread for each costs more than it saves: on 2 cores the
    tiny preset's batch-1 decision took 62 ms with 2 threads and 47 ms with 1
    (benchmarks/bench_model.py). Auto (the default): 1 thread for a single row on CPU; with more
    rows, or an explicit 0, torch's setting stays. The prefill (a GEMM) keeps all threads."""
    n = None
    if fast is not None and fast.device.type == "cpu":
        opt = fast.decode_threads
        n = (1 if rows == 1 else None) if opt is None else (opt or None)
    prev = torch.get_num_threads()
    change = n is not None and n != prev
    if change:
        torch.set_num_threads(n)
    try:
        yield
    finally:
        if change:
            torch.set_num_threads(prev)


def _as_dtype(d) -> torch.dtype:
    if isinstance(d, torch.dtype):
        return d
    try:
        return {"float32": torch.float32, "fp32": torch.float32, "bfloat16": torch.bfloat16, "bf16": torch.bfloat16}[str(d)]
    except KeyError:
        raise ValueError(f"fast-path dtype must be float32 or bfloat16, got {d!r}") from None


class FastLlama:
    """Prefill + one-token steps over a static cache. Inputs are left-padded.

    ``dtype``: the caller's dtype (inputs, returned states); ``compute_dtype``: the weights',
    cache's and activations' (default: ``dtype``); ``compiled``: run ``step`` as one compiled
    graph (static shapes; falls back to eager if compilation fails)."""

    def __init__(self, base, batch: int, max_len: int, dtype: torch.dtype, device, *, compute_dtype: torch.dtype | None = None, compiled: bool = False,
                 decode_threads: int | None = None):
        m = base.model
        c = base.config
        self.base = base
        self.device = torch.device(device)
        self.decode_threads = decode_threads  # None: auto (generation.decode_threads)
        self.layers = m.layers
        self.nh = c.num_attention_heads
        self.nkv = c.num_key_value_heads
        self.hd = getattr(c, "head_dim", None) or c.hidden_size // self.nh
        self.eps = c.rms_norm_eps
        self.scale = self.hd**-0.5
        self.out_dtype = dtype
        self.dt = dt = compute_dtype or dtype
        self.compiled = bool(compiled) and _compile_ok(base)
        if self.compiled:
            max_len = -(-max_len // CACHE_BUCKET) * CACHE_BUCKET
        self.max_len = max_len
        L = len(self.layers)
        self.k = torch.zeros(L, batch, self.nkv, max_len, self.hd, dtype=dt, device=device)
        self.v = torch.zeros_like(self.k)
        self.cos, self.sin = _rope_tables(base, max_len, self.hd, dt, device)  # (max_len, hd); sin carries rotate_half's sign
        half = self.hd // 2
        self.perm = torch.cat([torch.arange(half, self.hd), torch.arange(0, half)]).to(device)
        self.len = 0
        self.all_ok = True
        self.w, self.embed_w, self.norm_w, self.head_w = _fused_weights(base, self.nh * self.hd, self.scale, dt)
        self.flat = [t for w in self.w for t in w]
        self.key_ok = torch.zeros(batch, max_len, dtype=torch.bool, device=device)  # valid cache slots

    # ------------------------------------------------------------------ eager math
    def _rms(self, x, w):
        if x.dtype == torch.float32:
            return F.rms_norm(x, (x.shape[-1],), w, self.eps)  # one kernel; same math in fp32
        xf = x.float()
        return w * (xf * torch.rsqrt(xf.pow(2).mean(-1, keepdim=True) + self.eps)).to(x.dtype)

    def _rot(self, x, cos, sin):  # x (B, h, T, hd); cos (B, 1, T, hd)
        # x * cos + rotate_half(x) * sin, with rotate_half(x) = x[..., perm] * sign
        return torch.addcmul(x * cos, x.index_select(-1, self.perm), sin)

    def _attend(self, q, k, v, mask):
        """Plain masked attention with grouped KV heads (faster than CPU SDPA on strided
        cache views). q (B, nh, T, hd), k/v (B, nkv, e, hd), mask (B, 1, T|1, e) bool."""
        B, nh, T, hd = q.shape
        g = nh // self.nkv
        qg = q.reshape(B, self.nkv, g * T, hd)
        att = torch.matmul(qg, k.transpose(-1, -2))  # (B, nkv, g*T, e); q is pre-scaled
        if mask is not None:
            att = att.view(B, self.nkv, g, T, -1).masked_fill(~mask[:, :, None], float("-inf")).view(B, self.nkv, g * T, -1)
        if att.dtype != torch.float32:
            att = att.float().softmax(-1).to(q.dtype)
        else:
            att = att.softmax(-1)
        return torch.matmul(att, v).view(B, nh, T, hd)

    def _run(self, x: torch.Tensor, pos: torch.Tensor, new_ok: torch.Tensor | None) -> torch.Tensor:
        """x (B, T, d) at positions pos (B, T); new_ok (B, T) valid new tokens (None: all)
        -> (B, T, d) final-norm states, in the compute dtype."""
        B, T, _ = x.shape
        s, e = self.len, self.len + T
        if new_ok is None:
            self.key_ok[:, s:e] = True
        else:
            self.key_ok[:, s:e] = new_ok
        if T == 1:
            cos, sin = self.cos[pos][:, None], self.sin[pos][:, None]  # (B, 1, 1, hd)
            mask = None if self.all_ok else self.key_ok[:, None, None, :e]  # (B, 1, 1, e)
        else:
            cos, sin = self.cos[pos][:, None], self.sin[pos][:, None]  # (B, 1, T, hd)
            self.all_ok = new_ok is None or bool(new_ok.all())
            causal = torch.ones(T, e, dtype=torch.bool, device=x.device).tril(s)  # (T, e)
            mask = causal[None, None] & self.key_ok[:, None, None, :e]  # (B, 1, T, e)
            # a padding query row would see nothing: let it see itself to avoid NaN
            eye = torch.zeros(T, e, dtype=torch.bool, device=x.device)
            eye[torch.arange(T), s + torch.arange(T)] = True
            mask = mask | eye[None, None]
        nq, nk = self.nh * self.hd, self.nkv * self.hd
        for i in range(len(self.w)):
            w_qkv, w_o, w_gu, w_down, n1, n2 = self.w[i]
            h = self._rms(x, n1)
            qkv = F.linear(h, w_qkv)  # (B, T, nq + 2 nk)
            qk = self._rot(qkv[..., : nq + nk].view(B, T, self.nh + self.nkv, self.hd).transpose(1, 2), cos, sin)
            q, k = qk[:, : self.nh], qk[:, self.nh :]  # (B, nh, T, hd), (B, nkv, T, hd)
            v = qkv[..., nq + nk :].view(B, T, self.nkv, self.hd).transpose(1, 2)
            self.k[i, :, :, s:e], self.v[i, :, :, s:e] = k, v
            o = self._attend(q, self.k[i, :, :, :e], self.v[i, :, :, :e], mask)  # (B, nh, T, hd)
            x = torch.addmm(x.view(B * T, -1), o.transpose(1, 2).reshape(B * T, -1), w_o.t()).view(B, T, -1)
            h = self._rms(x, n2)
            gate, up = F.linear(h, w_gu).chunk(2, -1)
            x = torch.addmm(x.view(B * T, -1), (F.silu(gate) * up).view(B * T, -1), w_down.t()).view(B, T, -1)
        self.len = e
        return self._rms(x, self.norm_w)

    # ------------------------------------------------------------------ public
    def prefill(self, embeds: torch.Tensor, attention_mask: torch.Tensor, pos: torch.Tensor) -> torch.Tensor:
        """(B, L, d) embeddings -> (B, L, d) last-layer states (caller's dtype)."""
        am = attention_mask.bool()
        h = self._run(embeds.to(self.dt), pos, None if bool(am.all()) else am)
        return h.to(self.out_dtype)

    def expand(self, n: int) -> None:
        """Repeat every row's cache ``n`` times (rows b*n .. b*n+n-1 = row b): the N candidates
        of one prompt share its prefill."""
        if n == 1:
            return
        self.k = self.k.repeat_interleave(n, 1)
        self.v = self.v.repeat_interleave(n, 1)
        self.key_ok = self.key_ok.repeat_interleave(n, 0)

    def step(self, ids: torch.Tensor, pos: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """ids (B,), pos (B,) -> (last-layer state (B, d) in the caller's dtype, fp32 logits (B, V))."""
        if self.compiled:
            out = self._compiled_step(ids, pos)
            if out is not None:
                return out
        x = F.embedding(ids[:, None], self.embed_w)
        h = self._run(x, pos[:, None], None)[:, 0]  # (B, d)
        return h.to(self.out_dtype), F.linear(h, self.head_w).float()

    def _compiled_step(self, ids, pos):
        fn = _compiled_decode_step()
        if fn is None:
            self.compiled = False
            return None
        s = self.len
        if s >= self.max_len:
            raise RuntimeError("FastLlama: the static cache is full")
        try:
            h, logits, kn, vn = fn(ids, pos, self.key_ok, self.k, self.v, self.cos, self.sin, self.perm, self.embed_w, self.norm_w, self.head_w, self.flat, self.nh, self.nkv, self.hd, self.eps)
        except Exception as exc:  # compilation (or the compiled code) failed: eager from now on
            _disable_compile(self.base, exc)
            self.compiled = False
            return None
        self.k[:, :, :, s] = kn
        self.v[:, :, :, s] = vn
        self.key_ok[:, s] = True
        self.len = s + 1
        return h.to(self.out_dtype), logits


# ---------------------------------------------------------------------- compiled decode step
def _decode_step_math(ids, pos, key_ok, K, V, cos_t, sin_t, perm, embed_w, norm_w, head_w, flat, nh: int, nkv: int, hd: int, eps: float):
    """One token for every row over the whole static cache (slots with key_ok False masked)
    plus the token's own key/value, merged with an exact two-part softmax. Pure: returns
    (state (B, d), logits (B, V) fp32, new keys (L, B, nkv, hd), new values (L, B, nkv, hd))."""
    B = ids.shape[0]
    g = nh // nkv
    dt = embed_w.dtype
    x = F.embedding(ids, embed_w)  # (B, d)
    cos, sin = cos_t[pos][:, None], sin_t[pos][:, None]  # (B, 1, hd)
    mask = key_ok[:, None, None, :]  # (B, 1, 1, M)
    nq, nk = nh * hd, nkv * hd
    ks, vs = [], []
    n_layers = len(flat) // 6

    def rms(v, w):
        vf = v.float()
        return (vf * torch.rsqrt(vf.pow(2).mean(-1, keepdim=True) + eps)).to(dt) * w

    for i in range(n_layers):
        w_qkv, w_o, w_gu, w_down, n1, n2 = flat[6 * i : 6 * i + 6]
        qkv = F.linear(rms(x, n1), w_qkv)  # (B, nq + 2 nk)
        qk = qkv[:, : nq + nk].view(B, nh + nkv, hd)
        qk = qk * cos + qk[..., perm] * sin
        q, k = qk[:, :nh], qk[:, nh:]  # (B, nh, hd), (B, nkv, hd)
        v = qkv[:, nq + nk :].view(B, nkv, hd)
        ks.append(k)
        vs.append(v)
        qg = q.view(B, nkv, g, hd)
        sc = torch.matmul(qg, K[i].transpose(-1, -2)).float().masked_fill(~mask, float("-inf"))  # (B, nkv, g, M)
        sn = (qg * k[:, :, None]).sum(-1, keepdim=True).float()  # (B, nkv, g, 1): the token itself
        mx = torch.maximum(sc.amax(-1, keepdim=True), sn)
        pc, pn = (sc - mx).exp(), (sn - mx).exp()
        z = pc.sum(-1, keepdim=True) + pn
        o = (torch.matmul(pc, V[i].float()) + pn * v[:, :, None].float()) / z  # (B, nkv, g, hd)
        x = x + F.linear(o.to(dt).reshape(B, nq), w_o)
        gate, up = F.linear(rms(x, n2), w_gu).chunk(2, -1)
        x = x + F.linear(F.silu(gate) * up, w_down)
    h = rms(x, norm_w)
    return h, F.linear(h, head_w).float(), torch.stack(ks), torch.stack(vs)


_COMPILED = {"fn": None, "failed": False}


def _compiled_decode_step():
    if _COMPILED["failed"]:
        return None
    if _COMPILED["fn"] is None:
        try:
            _COMPILED["fn"] = torch.compile(_decode_step_math, dynamic=False, fullgraph=True)
        except Exception as exc:  # no inductor / no compiler on this machine
            _COMPILED["failed"] = True
            warnings.warn(f"mobilevla fast path: torch.compile unavailable ({exc!r}); using the eager step", stacklevel=3)
            return None
    return _COMPILED["fn"]


def _compile_ok(base) -> bool:
    return not getattr(base, "_mobilevla_compile_failed", False) and not _COMPILED["failed"]


def _disable_compile(base, exc) -> None:
    object.__setattr__(base, "_mobilevla_compile_failed", True)
    warnings.warn(f"mobilevla fast path: the compiled decode step failed ({type(exc).__name__}: {exc}); using the eager step", stacklevel=3)


# ---------------------------------------------------------------------- weights, rope
def _rope_tables(base, max_len: int, hd: int, dtype, device):
    pos = torch.arange(max_len, device=device)[None]
    dummy = torch.zeros(1, 1, hd, dtype=torch.float32, device=device)
    cos, sin = base.model.rotary_emb(dummy, pos)  # (1, max_len, hd), fp32
    half = hd // 2
    sign = torch.cat([-torch.ones(half), torch.ones(hd - half)]).to(device=device)
    return cos[0].to(dtype), (sin[0] * sign).to(dtype)


def _fused_weights(base, nq: int, scale: float, dtype: torch.dtype | None = None):
    """(per layer (W_qkv with the q rows pre-scaled by 1/sqrt(head_dim), W_o, W_gate_up, W_down,
    norm1, norm2), embedding, final norm, lm_head), in ``dtype`` (default: the weights'),
    cached on the module per dtype and rebuilt whenever any weight changed in place
    (``Tensor._version``) or was replaced."""
    layers = base.model.layers
    head = base.get_output_embeddings()
    emb, norm = base.model.embed_tokens.weight, base.model.norm.weight
    params = [p for lyr in layers for p in lyr.parameters()] + [emb, norm, head.weight]
    key = tuple((p.data_ptr(), p._version) for p in params)
    dtype = dtype or emb.dtype
    caches = getattr(base, "_mobilevla_fused", None)
    if not isinstance(caches, dict):
        caches = {}
    hit = caches.get(dtype)
    if hit is not None and hit[0] == key:
        return hit[1]

    def cast(t):
        return t if t.dtype == dtype else t.to(dtype)

    with torch.no_grad():
        w = []
        for lyr in layers:
            a, m = lyr.self_attn, lyr.mlp
            w.append(tuple(cast(t) for t in (
                torch.cat([a.q_proj.weight * scale, a.k_proj.weight, a.v_proj.weight], 0),
                a.o_proj.weight,
                torch.cat([m.gate_proj.weight, m.up_proj.weight], 0),
                m.down_proj.weight,
                lyr.input_layernorm.weight,
                lyr.post_attention_layernorm.weight,
            )))
        out = (w, cast(emb.detach()), cast(norm.detach()), cast(head.weight.detach()))
    caches = {k: v for k, v in caches.items() if v[0] == key}  # drop stale dtypes
    caches[dtype] = (key, out)
    object.__setattr__(base, "_mobilevla_fused", caches)
    return out
