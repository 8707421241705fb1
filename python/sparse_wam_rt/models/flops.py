"""FLOP counts of the reference WAM, dense or sparse (ALGORITHM.md section 5).

Every matmul counts ``2*m*n*k``; attention counts the query-key pairs actually
computed (block visibility: a pair that is masked out is not computed by the
engine's per-block attention), ``2*d`` FLOPs per pair and head for the
logits and ``2*d`` for the value product. Elementwise work (norms, RoPE,
modulation, softmax) is not counted.

A chunk is: ``prepare`` once (observation embedding, text prefix, text K/V,
and with ``cache_clean_kv`` the clean tokens' forward through the layers),
then per step one forward per guidance branch (of the tokens a step runs), dense on full steps and over
the packed sequence on sparse steps, plus, on profiled steps, the scorer's
action-to-future products (``2*d`` per action query, own-frame key and head,
conditional branch only). The CPU path's extra log-sum-exp of the action rows
is not counted: on CUDA the flash kernel returns it for free.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass, field

from ..fields import int_arg as _count, is_int
from .wam import WAMConfig

__all__ = ["FlopCount", "forward_flops", "prepare_flops", "scoring_flops", "chunk_flops", "attention_pairs"]


def _tokens_per_frame(cfg: WAMConfig, tokens_per_frame, name: str = "tokens_per_frame") -> int:
    """Ns by default, else a packed count in [1, Ns]."""
    if tokens_per_frame is None:
        return cfg.tokens_per_frame
    ns = _count(name, tokens_per_frame, 1)
    if ns > cfg.tokens_per_frame:
        raise ValueError(f"{name} must be <= Ns = {cfg.tokens_per_frame}, got {ns}")
    return ns


@dataclass
class FlopCount:
    """FLOPs by part; ``total`` is their sum."""

    parts: dict = field(default_factory=dict)

    @property
    def total(self) -> int:
        """Sum over parts."""
        return int(sum(self.parts.values()))

    def add(self, part: str, flops: int) -> None:
        """Adds ``flops`` to ``part``."""
        self.parts[part] = self.parts.get(part, 0) + int(flops)

    def scaled(self, factor: int) -> "FlopCount":
        """Every part times ``factor`` (an int >= 0, e.g. batch rows)."""
        factor = _count("factor", factor, 0)
        return FlopCount({k: v * factor for k, v in self.parts.items()})


def attention_pairs(cfg: WAMConfig, tokens_per_frame: int | None = None, *,
                    queries: tuple[str, ...] | None = None) -> int:
    """Query-key pairs per head of one joint attention of a step (the cached
    segments run no queries), or of the query segments ``queries``."""
    lengths = dict(cfg.segments(_tokens_per_frame(cfg, tokens_per_frame)))
    if queries is None:
        queries = tuple(n for n in lengths if n not in cfg.cached_segments)
    elif isinstance(queries, str) or not all(isinstance(q, str) and q in lengths for q in queries):
        raise ValueError(f"queries must be a tuple of segment names among {tuple(lengths)}, got {queries!r}")
    vis = cfg.visibility()
    return sum(lengths[q] * sum(lengths[k] for k in vis[q]) for q in queries)


def _streams(cfg: WAMConfig, tokens_per_frame: int):
    """(tokens, hidden, ffn) per expert stream of a step."""
    total = sum(n for name, n in cfg.segments(tokens_per_frame) if name not in cfg.cached_segments)
    if not cfg.mixture_of_transformers:
        return [(total, cfg.video_hidden, cfg.video_ffn)]
    return [(total - cfg.action_horizon, cfg.video_hidden, cfg.video_ffn),
            (cfg.action_horizon, cfg.action_hidden, cfg.action_ffn)]


def _add_layers(c: FlopCount, cfg: WAMConfig, n: int, h: int, f: int, *, kv_layers: int, layers: int) -> None:
    """The token-wise matmuls of ``n`` tokens of one expert (hidden h, FFN f):
    q/k/v projections in ``kv_layers`` layers, everything after the joint
    attention (out projection, text cross-attention, FFN) in ``layers``."""
    nh, nkv, d = cfg.num_heads, cfg.num_kv_heads, cfg.head_dim
    c.add("qkv", kv_layers * 2 * n * h * (nh + 2 * nkv) * d)
    c.add("out_proj", layers * 2 * n * nh * d * h)
    c.add("ffn", layers * (3 if cfg.ffn_activation == "swiglu" else 2) * 2 * n * h * f)
    if cfg.text_mode == "cross":
        c.add("cross_proj", layers * 2 * (2 * n * h * nh * d))
        c.add("cross_attention", layers * 4 * n * cfg.text_tokens * nh * d)


def forward_flops(cfg: WAMConfig, *, tokens_per_frame: int | None = None, batch: int = 1) -> FlopCount:
    """One denoiser forward (``forward_tokens``) over ``batch`` rows.

    Args:
        tokens_per_frame: Ns (dense, default) or Kc + Ks (packed).
    """
    ns = _tokens_per_frame(cfg, tokens_per_frame)
    batch = _count("batch", batch, 0)
    n_fut, H = cfg.future_frames * ns, cfg.action_horizon
    nh, d = cfg.num_heads, cfg.head_dim
    dv, da = cfg.video_hidden, cfg.action_hidden
    c = FlopCount()
    c.add("embed", 2 * n_fut * cfg.latent_channels * dv + 2 * H * cfg.action_dim * da)
    streams = _streams(cfg, ns)
    # Time embedding of two timesteps (clean and noisy) per row, then per-stream projections.
    c.add("time", 2 * (2 * 256 * dv + 2 * dv * dv + sum(2 * dv * 8 * h for _, h, _ in streams)))
    L = cfg.num_layers
    for n, h, f in streams:
        _add_layers(c, cfg, n, h, f, kv_layers=L, layers=L)
    c.add("attention", L * 4 * attention_pairs(cfg, ns) * nh * d)
    c.add("head", 2 * n_fut * dv * cfg.latent_channels + 2 * H * da * cfg.action_dim)
    return c.scaled(batch)


def prepare_flops(cfg: WAMConfig, *, batch: int = 1) -> FlopCount:
    """``JointWAM.prepare`` over ``batch`` rows (all guidance branches)."""
    batch = _count("batch", batch, 0)
    c = FlopCount()
    c.add("embed", 2 * cfg.tokens_per_frame * cfg.latent_channels * cfg.video_hidden)
    if cfg.text_mode == "prefix":
        c.add("embed", 2 * cfg.text_tokens * cfg.text_dim * cfg.video_hidden)
    if cfg.text_mode == "cross":
        experts = 2 if cfg.mixture_of_transformers else 1
        c.add("cross_proj", cfg.num_layers * experts * 2 * (2 * cfg.text_tokens * cfg.text_dim * cfg.num_heads * cfg.head_dim))
    if cfg.cached_segments:
        # The clean tokens' forward (video expert, sigma 0): keys and values in
        # every layer; attention output, text cross-attention and FFN in all
        # but the last, whose outputs would feed nothing.
        lengths = dict(cfg.segments())
        n = sum(lengths[name] for name in cfg.cached_segments)
        dv, L = cfg.video_hidden, cfg.num_layers
        c.add("time", 2 * 256 * dv + 2 * dv * dv + 2 * dv * 8 * dv)
        _add_layers(c, cfg, n, dv, cfg.video_ffn, kv_layers=L, layers=L - 1)
        c.add("attention", (L - 1) * 4 * attention_pairs(cfg, queries=cfg.cached_segments)
              * cfg.num_heads * cfg.head_dim)
    return c.scaled(batch)


def scoring_flops(cfg: WAMConfig, *, batch: int = 1) -> int:
    """Profiler matmuls of one full step: every layer, conditional branch."""
    batch = _count("batch", batch, 0)
    return (cfg.num_layers * 2 * cfg.num_heads * cfg.action_horizon * cfg.tokens_per_frame * cfg.head_dim
            * batch)


def chunk_flops(cfg: WAMConfig, *, kept_per_frame: int | None = None, full_steps=(0,), num_steps: int | None = None,
                guidance_scale: float | None = None, batch: int = 1) -> dict:
    """FLOPs of one action chunk.

    Args:
        kept_per_frame: Kc + Ks (1..Ns) for Sparse-WAM; ``None`` for the dense chunk.
        full_steps: steps that run dense (sparse chunk only): non-negative
            ints including 0, as ``SparseConfig.full_steps``; those past the
            last step are ignored, as the engine ignores them.
        num_steps, guidance_scale: default to the config's sampler settings
            (a guidance scale other than 1 runs two rows per sample).
        batch: B samples.

    Returns:
        ``{"prepare", "forward", "scoring", "total"}`` in FLOPs.
    """
    steps = cfg.num_steps if num_steps is None else _count("num_steps", num_steps, 1)
    batch = _count("batch", batch, 0)
    w = cfg.guidance_scale if guidance_scale is None else guidance_scale
    if isinstance(w, bool) or not isinstance(w, numbers.Real) or not math.isfinite(w):
        raise ValueError(f"guidance_scale must be a finite number, got {guidance_scale!r}")
    if w != 1.0 and cfg.text_mode == "none":
        raise ValueError(f"guidance_scale={w} needs text conditioning to drop; {cfg.name} has none")
    if kept_per_frame is not None:
        kept_per_frame = _tokens_per_frame(cfg, kept_per_frame, "kept_per_frame")
        if isinstance(full_steps, (str, bytes)) or not hasattr(full_steps, "__iter__"):
            raise ValueError(f"full_steps must be a sequence of step indices, e.g. (0,), got {full_steps!r}")
        full_steps = tuple(full_steps)
        if any(not is_int(k) or k < 0 for k in full_steps) \
                or 0 not in full_steps:
            raise ValueError(f"full_steps must be non-negative ints including step 0, got {full_steps!r}")
    rows = batch * (1 if w == 1.0 else 2)
    prep = prepare_flops(cfg, batch=rows).total
    dense = forward_flops(cfg, batch=rows).total
    if kept_per_frame is None:
        fwd, score = steps * dense, 0
    else:
        full = len([k for k in set(full_steps) if k < steps])
        packed = forward_flops(cfg, tokens_per_frame=kept_per_frame, batch=rows).total
        fwd = full * dense + (steps - full) * packed
        score = full * scoring_flops(cfg, batch=batch)
    return {"prepare": prep, "forward": fwd, "scoring": score, "total": prep + fwd + score}
