"""A reference joint video-action diffusion transformer (WAM).

One denoiser forward takes the clean current latent frame (the observation),
F noisy future latent frames of Ns tokens each, H noisy action tokens and the
noise level sigma, and returns flow-matching velocities for the future tokens
and the actions. Every layer runs **one joint attention** over

    [text prefix (optional)] [observation Ns] [future F*Ns, frame-major] [actions H]

with, depending on the configuration:

* a mixture of transformers (``mixture_of_transformers=True``, FastWAM): a
  video expert and an action expert with their own hidden sizes, norms,
  projections and FFNs, whose queries/keys/values meet in one shared head
  space for the joint attention; otherwise one expert for all tokens (Cosmos);
* GQA (``num_kv_heads < num_heads``);
* FastWAM-style block visibility (``attention_mask="fastwam"``: observation
  tokens see no future frame, video tokens see no action token, action
  tokens see all) or full attention (``"full"``); a text prefix sees itself;
* 3D RoPE on video tokens (frame, row, column; camera views side by side) and
  1D RoPE on actions and text;
* per-token timestep modulation (adaLN, Wan-style): the observation and the
  text are clean (sigma = 0), future and action tokens carry the step's sigma.
  Clean tokens lead every stream, so the modulation is applied per segment
  with broadcast vectors (:class:`Modulation`), never as a per-token tensor;
* RMS q/k normalisation per head;
* optional text conditioning, by per-expert cross-attention (``"cross"``;
  text K/V computed once per chunk) or as a prefix of the joint sequence
  (``"prefix"``);
* optionally (``cache_clean_kv=True``) the per-layer keys and values of the
  clean segments that see only clean segments computed once per chunk
  (FastWAM's block mask: the observation and a text prefix; full attention:
  a text prefix): their modulation is sigma 0's and their text K/V is the
  chunk's, so their hidden states are the same at every step; a step then
  runs the other tokens only and attends them to the cached keys (exact,
  not an approximation).

Weights are seeded random (no pretrained weights are available);
``load_state_dict`` takes a checkpoint of the same configuration.

The forward is split so that a sparse engine can run it on a packed sequence:
``prepare`` builds the step-invariant :class:`WAMContext` once per chunk and
``forward_tokens`` runs one step, taking every length from its inputs and
calling ``attend(layer, q, k, v)`` at each joint attention (default: the
model's own masked SDPA; with ``cache_clean_kv``, q holds the tokens of the
segments that are not cached, and k, v the cached ones ahead of theirs).
``forward`` chains the two.
"""

from __future__ import annotations

import functools
import itertools
import math
import numbers
from dataclasses import dataclass, field, replace
from typing import Callable

import torch
import torch.nn as nn
import torch.nn.functional as F

from ..fields import is_int
from .rope import rope_angles_1d, rope_angles_3d, rope_factors, rope_table, rotate, video_positions

__all__ = ["WAMConfig", "WAMInputs", "WAMContext", "JointWAM"]


@dataclass(frozen=True)
class WAMConfig:
    """Shapes and options of a :class:`JointWAM`.

    Attributes (all ints positive unless noted):
        name: preset name (used by ``SparseConfig.for_preset``).
        num_layers: L.
        video_hidden, action_hidden: expert hidden sizes (equal without MoT).
        num_heads, num_kv_heads, head_dim: Nh, Nkv (GQA when smaller), d.
        video_ffn, action_ffn: FFN inner sizes.
        ffn_activation: ``"gelu"`` (2 matrices, tanh GELU) or ``"swiglu"`` (3).
        mixture_of_transformers: separate video and action experts.
        frame_grid: ``((rows, cols), ...)`` per camera view; Ns = sum rows*cols.
        future_frames: F.
        action_horizon: H (a multiple of F for Pilot's scoring).
        action_dim: A, numbers per action token.
        latent_channels: C, numbers per latent token (patchified latent).
        text_mode: ``"none"``, ``"cross"`` or ``"prefix"``.
        text_tokens, text_dim: text length T and embedding width.
        attention_mask: ``"fastwam"`` (block visibility) or ``"full"``.
        cache_clean_kv: compute the keys and values of every layer of the
            clean segments that see only clean segments (``cached_segments``)
            once per chunk in ``prepare``, instead of their whole forward at
            every step (see the module docstring); needs such a segment: the
            block mask, or a text prefix.
        rope_theta: rotary base.
        num_steps, shift, guidance_scale: the backbone's sampler defaults.
        notes: free text (which dimensions are assumed rather than public).
    """

    name: str
    num_layers: int
    video_hidden: int
    action_hidden: int
    num_heads: int
    num_kv_heads: int
    head_dim: int
    video_ffn: int
    action_ffn: int
    frame_grid: tuple[tuple[int, int], ...]
    future_frames: int
    action_horizon: int = 32
    action_dim: int = 7
    latent_channels: int = 64
    ffn_activation: str = "gelu"
    mixture_of_transformers: bool = True
    text_mode: str = "none"
    text_tokens: int = 0
    text_dim: int = 0
    attention_mask: str = "fastwam"
    cache_clean_kv: bool = False
    rope_theta: float = 10000.0
    num_steps: int = 10
    shift: float = 5.0
    guidance_scale: float = 1.0
    notes: str = field(default="", compare=False)

    def __post_init__(self):
        ints = ("num_layers", "video_hidden", "action_hidden", "num_heads", "num_kv_heads", "head_dim",
                "video_ffn", "action_ffn", "future_frames", "action_horizon", "action_dim",
                "latent_channels", "num_steps")
        for name, least in [(n, 1) for n in ints] + [("text_tokens", 0), ("text_dim", 0)]:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < least:
                kind = "positive" if least else "non-negative"
                raise ValueError(f"WAMConfig.{name} must be a {kind} int, got {v!r}")
        try:
            grid = tuple((r, c) for r, c in self.frame_grid)
        except (TypeError, ValueError):
            grid = None
        if not grid or any(not is_int(x) or x < 1 for view in grid for x in view):
            raise ValueError(f"WAMConfig.frame_grid must be ((rows, cols), ...) with positive int sizes, "
                             f"got {self.frame_grid!r}")
        object.__setattr__(self, "frame_grid", tuple((int(r), int(c)) for r, c in grid))
        for name, positive in (("rope_theta", True), ("shift", True), ("guidance_scale", False)):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, numbers.Real) or not math.isfinite(v) or (positive and v <= 0):
                raise ValueError(f"WAMConfig.{name} must be a finite number{' > 0' if positive else ''}, got {v!r}")
        if not isinstance(self.mixture_of_transformers, bool):
            raise ValueError(f"WAMConfig.mixture_of_transformers must be a bool, got {self.mixture_of_transformers!r}")
        if self.num_heads % self.num_kv_heads:
            raise ValueError(f"WAMConfig: num_heads={self.num_heads} must be a multiple of "
                             f"num_kv_heads={self.num_kv_heads}")
        if self.head_dim % 2 or self.head_dim < 6:
            raise ValueError(f"WAMConfig.head_dim must be even and >= 6 (3D RoPE), got {self.head_dim}")
        if not self.mixture_of_transformers and self.action_hidden != self.video_hidden:
            raise ValueError(f"WAMConfig: without mixture_of_transformers one expert serves all tokens, so "
                             f"action_hidden ({self.action_hidden}) must equal video_hidden ({self.video_hidden})")
        if self.ffn_activation not in ("gelu", "swiglu"):
            raise ValueError(f"WAMConfig.ffn_activation must be 'gelu' or 'swiglu', got {self.ffn_activation!r}")
        if self.text_mode not in ("none", "cross", "prefix"):
            raise ValueError(f"WAMConfig.text_mode must be 'none', 'cross' or 'prefix', got {self.text_mode!r}")
        if self.text_mode != "none" and (self.text_tokens < 1 or self.text_dim < 1):
            raise ValueError(f"WAMConfig: text_mode={self.text_mode!r} needs text_tokens >= 1 and text_dim >= 1, "
                             f"got {self.text_tokens} and {self.text_dim}")
        if self.attention_mask not in ("fastwam", "full"):
            raise ValueError(f"WAMConfig.attention_mask must be 'fastwam' or 'full', got {self.attention_mask!r}")
        if not isinstance(self.cache_clean_kv, bool):
            raise ValueError(f"WAMConfig.cache_clean_kv must be a bool, got {self.cache_clean_kv!r}")
        if self.cache_clean_kv and not self.cached_segments:
            raise ValueError(f"WAMConfig: cache_clean_kv=True needs a clean segment that sees only clean ones: "
                             f"attention_mask='fastwam' or text_mode='prefix' (with attention_mask="
                             f"{self.attention_mask!r} and text_mode={self.text_mode!r} the observation sees "
                             "the noisy tokens, so its keys and values change from step to step)")
        if self.guidance_scale != 1.0 and self.text_mode == "none":
            raise ValueError(f"WAMConfig: guidance_scale={self.guidance_scale} needs text conditioning to drop "
                             "(text_mode 'cross' or 'prefix')")

    @property
    def tokens_per_frame(self) -> int:
        """Ns: tokens of one latent frame over all camera views."""
        return sum(r * c for r, c in self.frame_grid)

    @property
    def prefix_tokens(self) -> int:
        """Text tokens inside the joint sequence (0 unless text_mode is 'prefix')."""
        return self.text_tokens if self.text_mode == "prefix" else 0

    def segments(self, tokens_per_frame: int | None = None) -> list[tuple[str, int]]:
        """``[(name, length), ...]`` of the joint sequence, in order."""
        ns = self.tokens_per_frame if tokens_per_frame is None else tokens_per_frame
        segs = [("text", self.text_tokens)] if self.text_mode == "prefix" else []
        return segs + [("obs", self.tokens_per_frame), ("future", self.future_frames * ns),
                       ("action", self.action_horizon)]

    @property
    def clean_segments(self) -> tuple[str, ...]:
        """Names of the clean segments (sigma 0, leading the sequence): text prefix, observation."""
        return ("text", "obs") if self.text_mode == "prefix" else ("obs",)

    @functools.cached_property  # read per segment by the layout, prepare and the FLOP count
    def cached_segments(self) -> tuple[str, ...]:
        """The segments whose keys and values ``prepare`` computes (none unless
        cache_clean_kv): the leading clean segments that see only each other
        (the block mask: text and observation; full attention: text)."""
        if not self.cache_clean_kv:
            return ()
        vis, cached = self.visibility(), []
        for name in self.clean_segments:
            if not set(vis[name]) <= set(cached) | {name}:
                break
            cached.append(name)
        return tuple(cached)

    def visibility(self) -> dict[str, tuple[str, ...]]:
        """Key segments each query segment sees (see the module docstring)."""
        ctx = ("text",) if self.text_mode == "prefix" else ()
        if self.attention_mask == "fastwam":
            vis = {"obs": ctx + ("obs",), "future": ctx + ("obs", "future"),
                   "action": ctx + ("obs", "future", "action")}
        else:
            everything = ctx + ("obs", "future", "action")
            vis = {name: everything for name in ("obs", "future", "action")}
        if ctx:
            vis["text"] = ("text",)
        return vis

    def replace(self, **changes) -> "WAMConfig":
        """A validated copy with ``changes`` applied."""
        return replace(self, **changes)


@dataclass
class WAMInputs:
    """Conditions of one action chunk.

    Attributes:
        observation: (B, Ns, C) clean current latent frame as tokens.
        text: (B, T, text_dim) text embedding, or ``None`` (needs text_mode 'none').
    """

    observation: torch.Tensor
    text: torch.Tensor | None = None


@dataclass
class WAMContext:
    """Step-invariant inputs of one chunk (what ``JointWAM.prepare`` returns).

    Attributes:
        rope: (1 or B', Nq, 2, d) rotary table (see :func:`~.rope.rope_table`)
            per token a step computes (Nq: the joint sequence less the cached
            segments), in the model dtype.
        observation: (B', Ns, Dv) embedded observation tokens, or ``None``
            where it is a cached segment (the steps read its keys and values only).
        text_prefix: (B', T, Dv) embedded text prefix, or ``None`` (no
            prefix, or a cached segment).
        text_kv: per layer, per stream ``(k, v)`` (B', Nh, T, d) of the text
            cross-attention, or ``None``.
        batch: B'.
        clean_kv: with ``cache_clean_kv``, per layer ``(k, v)`` (B', n_cached,
            Nkv, d) of the cached segments' tokens (after q/k norm and RoPE,
            tokens on dim 1), which every step's joint attention prepends to
            its own; else ``None``.
    """

    rope: torch.Tensor
    observation: torch.Tensor | None
    text_prefix: torch.Tensor | None
    text_kv: list | None
    batch: int
    clean_kv: list | None = None


def _sinusoid(t: torch.Tensor, dim: int) -> torch.Tensor:
    """Sinusoidal embedding (B, dim) float32 of timesteps t (B,)."""
    half = dim // 2
    freqs = torch.exp(-math.log(10000.0) * torch.arange(half, device=t.device, dtype=torch.float32) / half)
    args = t.float()[:, None] * freqs[None]
    return torch.cat([args.cos(), args.sin()], dim=-1)


class Modulation:
    """adaLN terms of one stream for one layer (or the output head), per segment.

    A stream's tokens are ``n_clean`` clean tokens (text, observation: sigma
    0) followed by noisy ones (future, actions: the step's sigma), so each
    term is one vector per (row, segment) and is applied to the two segment
    views in place by broadcasting: no (B', n, terms, D) tensor is built.

    Args:
        terms: (B', 2, k, D): ``[:, 0]`` clean, ``[:, 1]`` noisy; the scale
            terms already include the ``1 +``.
        n_clean: clean tokens at the start of the stream (a Python int: the
            split is static, which CUDA graphs and torch.compile need).
        n_tokens: tokens in the stream.
    """

    def __init__(self, terms: torch.Tensor, n_clean: int, n_tokens: int):
        # Every (segment, term) vector as a (B', 1, D) view, made by one unbind
        # per segment: a handful of view ops per layer instead of three per use
        # (eager steps of the smaller presets are bound by host time per op).
        # A tensor over the stream splits into its non-empty segments with one
        # split (none where a single segment covers it).
        by_segment = terms.unsqueeze(-2).unbind(1)  # 2 x (B', k, 1, D)
        used = [(which, b - a) for which, (a, b) in enumerate(((0, n_clean), (n_clean, n_tokens))) if b > a]
        self.n_tokens = n_tokens
        self.sizes = [size for _, size in used]
        self.segment_terms = [by_segment[which].unbind(1) for which, _ in used]

    def _segments(self, t: torch.Tensor):
        if t.shape[1] != self.n_tokens:
            raise ValueError(f"Modulation: expected {self.n_tokens} tokens on dim 1, got shape {tuple(t.shape)}")
        return (t,) if len(self.sizes) == 1 else t.split(self.sizes, dim=1)

    def affine(self, h: torch.Tensor, scale: int, shift: int) -> torch.Tensor:
        """``h = h * terms[scale] + terms[shift]`` per segment, in place; returns ``h``."""
        for seg, term in zip(self._segments(h), self.segment_terms):
            seg.mul_(term[scale]).add_(term[shift])
        return h

    def gated_add(self, x: torch.Tensor, y: torch.Tensor, gate: int) -> torch.Tensor:
        """``x += y * terms[gate]`` per segment, in place; returns ``x``."""
        for xs, ys, term in zip(self._segments(x), self._segments(y), self.segment_terms):
            xs.addcmul_(ys, term[gate])
        return x


#: Slots of the eight per-stream time terms: attention shift/scale/gate, FFN
#: shift/scale/gate, head shift/scale. Scales get their ``1 +`` once per forward.
_SCALE_SLOTS = (1, 4, 7)


class FeedForward(nn.Module):
    """Token-wise FFN: GELU(tanh) with 2 matrices or SwiGLU with 3."""

    def __init__(self, hidden: int, inner: int, activation: str):
        super().__init__()
        self.activation = activation
        self.up = nn.Linear(hidden, inner)
        self.gate = nn.Linear(hidden, inner) if activation == "swiglu" else None
        self.down = nn.Linear(inner, hidden)

    def forward(self, x):
        """x (..., hidden) -> (..., hidden)."""
        if self.gate is not None:
            return self.down(F.silu(self.gate(x)) * self.up(x))
        return self.down(F.gelu(self.up(x), approximate="tanh"))


class TextCrossAttention(nn.Module):
    """Cross-attention from one expert's tokens to the text (Nh heads of d)."""

    def __init__(self, hidden: int, text_dim: int, heads: int, head_dim: int):
        super().__init__()
        self.heads, self.head_dim = heads, head_dim
        self.norm = nn.LayerNorm(hidden, eps=1e-6)
        self.q = nn.Linear(hidden, heads * head_dim)
        self.k = nn.Linear(text_dim, heads * head_dim)
        self.v = nn.Linear(text_dim, heads * head_dim)
        self.q_norm = nn.RMSNorm(head_dim, eps=1e-6)
        self.k_norm = nn.RMSNorm(head_dim, eps=1e-6)
        self.out = nn.Linear(heads * head_dim, hidden)

    def _heads(self, x):
        return x.unflatten(-1, (self.heads, self.head_dim)).transpose(1, 2)

    def text_kv(self, text: torch.Tensor):
        """K/V (B, Nh, T, d) of the text; step-invariant, computed once per chunk."""
        return self.k_norm(self._heads(self.k(text))), self._heads(self.v(text))

    def forward(self, x, kv):
        """x (B, n, hidden), kv from :meth:`text_kv` -> (B, n, hidden)."""
        q = self.q_norm(self._heads(self.q(self.norm(x))))
        o = F.scaled_dot_product_attention(q, kv[0], kv[1])
        return self.out(o.transpose(1, 2).flatten(2))


class ExpertLayer(nn.Module):
    """One layer's weights for one token stream (video, action, or all tokens)."""

    def __init__(self, cfg: WAMConfig, hidden: int, ffn: int):
        super().__init__()
        self.heads, self.kv_heads, self.head_dim = cfg.num_heads, cfg.num_kv_heads, cfg.head_dim
        qkv = (cfg.num_heads + 2 * cfg.num_kv_heads) * cfg.head_dim
        self.norm_attn = nn.LayerNorm(hidden, elementwise_affine=False, eps=1e-6)
        self.qkv = nn.Linear(hidden, qkv)
        self.q_norm = nn.RMSNorm(cfg.head_dim, eps=1e-6)
        self.k_norm = nn.RMSNorm(cfg.head_dim, eps=1e-6)
        self.out = nn.Linear(cfg.num_heads * cfg.head_dim, hidden)
        self.cross = (TextCrossAttention(hidden, cfg.text_dim, cfg.num_heads, cfg.head_dim)
                      if cfg.text_mode == "cross" else None)
        self.norm_ffn = nn.LayerNorm(hidden, elementwise_affine=False, eps=1e-6)
        self.ffn = FeedForward(hidden, ffn, cfg.ffn_activation)
        # Per-layer offset of the six adaLN terms (shift/scale/gate for attention and FFN).
        self.modulation = nn.Parameter(torch.randn(1, 6, hidden) / hidden ** 0.5)

    def qkv_heads(self, x, mod: Modulation):
        """q (B, n, Nh, d), k and v (B, n, Nkv, d) after q/k norm, before RoPE (tokens on dim 1)."""
        h = mod.affine(self.norm_attn(x), 1, 0)
        q, k, v = self.qkv(h).split([self.heads * self.head_dim, self.kv_heads * self.head_dim,
                                     self.kv_heads * self.head_dim], dim=-1)
        def heads(t):
            return t.unflatten(-1, (-1, self.head_dim))
        return self.q_norm(heads(q)), self.k_norm(heads(k)), heads(v)

    def finish(self, x, attn, mod: Modulation, text_kv):
        """Residual updates after the joint attention, in place on ``x``; ``attn`` is (B, n, Nh*d)."""
        mod.gated_add(x, self.out(attn), 2)
        if self.cross is not None:
            x.add_(self.cross(x, text_kv))
        h = mod.affine(self.norm_ffn(x), 4, 3)
        return mod.gated_add(x, self.ffn(h), 5)


class JointBlock(nn.Module):
    """One transformer layer: per-stream experts around one joint attention."""

    def __init__(self, cfg: WAMConfig):
        super().__init__()
        self.video = ExpertLayer(cfg, cfg.video_hidden, cfg.video_ffn)
        self.action = ExpertLayer(cfg, cfg.action_hidden, cfg.action_ffn) if cfg.mixture_of_transformers else None

    def experts(self) -> list[ExpertLayer]:
        """The experts of the model's streams: [video, action] with MoT, else [shared]."""
        return [self.video] if self.action is None else [self.video, self.action]

    def forward(self, streams, stream_terms, clean_tokens, rope, text_kv, attend, layer: int, clean_kv=None):
        """One layer over the streams (updated in place and returned).

        ``stream_terms[s]`` is (B', 2, 6, D_s) time terms (clean, noisy) with
        the scales' ``1 +``; the layer adds its own offset. ``clean_tokens[s]``:
        clean tokens leading stream s. ``rope``: the forward's
        :func:`~.rope.rope_factors` ``(cos, sin)``. ``clean_kv``: the cached
        clean ``(k, v)`` of this layer, prepended to the keys and values (the
        streams then hold none of the cached tokens), or ``None``.
        """
        experts = self.experts()
        mods = [Modulation(t + expert.modulation, c, x.shape[1])
                for expert, t, c, x in zip(experts, stream_terms, clean_tokens, streams)]
        parts = [expert.qkv_heads(x, m) for expert, x, m in zip(experts, streams, mods)]
        # Joint sequence in layout order, tokens on dim 1; one stream needs no copy.
        # The cached clean values lead the step's in one concatenation; the
        # cached keys are already rotated, so they join after the rotation.
        qs, ks, vs = zip(*parts)
        if clean_kv is not None:
            vs = (clean_kv[1], *vs)
        q, k, v = (t[0] if len(t) == 1 else torch.cat(t, dim=1) for t in (qs, ks, vs))
        q, k = rotate(q, *rope), rotate(k, *rope)
        if clean_kv is not None:
            k = torch.cat([clean_kv[0], k], dim=1)
        out = attend(layer, q.transpose(1, 2), k.transpose(1, 2), v.transpose(1, 2))
        out = out.transpose(1, 2).flatten(2)  # (B, Nq, Nh*d): the streams' tokens
        outs = out.split([x.shape[1] for x in streams], dim=1)
        kv = text_kv if text_kv is not None else [None] * len(streams)
        return [expert.finish(x, o, m, c) for expert, x, o, m, c in zip(experts, streams, outs, mods, kv)]


class JointWAM(nn.Module):
    """Reference joint video-action DiT (see the module docstring).

    Call ``model(inputs, x_future, x_action, sigma)`` for one dense denoiser
    forward with the model's own masked attention.
    """

    def __init__(self, config: WAMConfig):
        super().__init__()
        cfg = self.config = config
        dv, da = cfg.video_hidden, cfg.action_hidden
        self.patch_embed = nn.Linear(cfg.latent_channels, dv)
        self.action_embed = nn.Linear(cfg.action_dim, da)
        self.text_embed = nn.Linear(cfg.text_dim, dv) if cfg.text_mode == "prefix" else None
        self.time_freq_dim = 256
        self.time_embed = nn.Sequential(nn.Linear(self.time_freq_dim, dv), nn.SiLU(), nn.Linear(dv, dv))
        hiddens = [dv, da] if cfg.mixture_of_transformers else [dv]
        # Per stream: the six per-layer adaLN terms and the head's shift/scale.
        self.time_proj = nn.ModuleList(nn.Sequential(nn.SiLU(), nn.Linear(dv, 8 * h)) for h in hiddens)
        self.blocks = nn.ModuleList(JointBlock(cfg) for _ in range(cfg.num_layers))
        self.head_norms = nn.ModuleList(nn.LayerNorm(h, elementwise_affine=False, eps=1e-6) for h in hiddens)
        self.video_head = nn.Linear(dv, cfg.latent_channels)
        self.action_head = nn.Linear(da, cfg.action_dim)
        self._tables: dict = {}  # rotary tables per (device, dtype) (not weights)
        # (8, 1): 1 in the scale slots, added once per forward; a buffer so that
        # it follows .to() and never needs a host-to-device copy inside a graph.
        ones = torch.zeros(8, 1)
        ones[list(_SCALE_SLOTS)] = 1.0
        self.register_buffer("scale_ones", ones, persistent=False)

    # -- once per chunk ------------------------------------------------------

    def rope_table(self, dtype: torch.dtype = torch.float32) -> torch.Tensor:
        """(1, N, 2, d) rotary table of the full joint sequence in ``dtype``, layout order
        (CPU; cached segments included)."""
        cfg = self.config
        parts = []
        if cfg.text_mode == "prefix":
            parts.append(rope_angles_1d(torch.arange(cfg.text_tokens), cfg.head_dim, cfg.rope_theta))
        # Observation is latent frame 0, future frames are 1..F.
        pos = video_positions(cfg.frame_grid, 1 + cfg.future_frames)
        parts.append(rope_angles_3d(pos, cfg.head_dim, cfg.rope_theta))
        parts.append(rope_angles_1d(torch.arange(cfg.action_horizon), cfg.head_dim, cfg.rope_theta))
        return rope_table(torch.cat(parts), dtype)[None]

    def _rope_on(self, device, dtype) -> torch.Tensor:
        """The rotary table on ``device`` in ``dtype``, built once per (device, dtype)."""
        key = (str(device), dtype)
        if key not in self._tables:
            self._tables[key] = self.rope_table(dtype).to(device)
        return self._tables[key]

    def prepare(self, inputs: WAMInputs, *, unconditional: bool = False) -> WAMContext:
        """Step-invariant inputs of one chunk.

        Args:
            inputs: observation (B, Ns, C) and text (B, T, text_dim) or None.
            unconditional: batch the unconditional branch (text replaced by
                zeros) behind the conditional one: B' = 2B.
        """
        cfg = self.config
        obs, text = inputs.observation, inputs.text
        self._check_inputs(obs, text)
        if unconditional:
            if text is None:
                raise ValueError("classifier-free guidance needs WAMInputs.text to drop; got text=None")
            obs = torch.cat([obs, obs])
            text = torch.cat([text, torch.zeros_like(text)])
        device, dtype = self.patch_embed.weight.device, self.patch_embed.weight.dtype
        text = text.to(device, dtype) if text is not None and cfg.text_mode != "none" else None
        text_kv = None
        if cfg.text_mode == "cross":
            text_kv = [[expert.cross.text_kv(text) for expert in block.experts()] for block in self.blocks]
        rope = self._rope_on(device, dtype)
        observation = self.patch_embed(obs.to(device, dtype))
        text_prefix = self.text_embed(text) if cfg.text_mode == "prefix" else None
        clean_kv = None
        if cfg.cache_clean_kv:  # the cached segments' forward through the layers
            self._check_inference()
            cached = [t for name, t in (("text", text_prefix), ("obs", observation)) if name in cfg.cached_segments]
            n_cached = sum(t.shape[1] for t in cached)
            clean_kv = self._clean_kv(torch.cat(cached, dim=1), rope[:, :n_cached], text_kv)
            # The steps read only the cache there: the embeddings would be step inputs no step reads.
            rope = rope[:, n_cached:]
            text_prefix = None if "text" in cfg.cached_segments else text_prefix
            observation = None if "obs" in cfg.cached_segments else observation
        return WAMContext(rope=rope, observation=observation, text_prefix=text_prefix, text_kv=text_kv,
                          batch=obs.shape[0], clean_kv=clean_kv)

    def _clean_kv(self, x: torch.Tensor, rope: torch.Tensor, text_kv) -> list:
        """Per layer ``(k, v)`` (B', n, Nkv, d) of the cached tokens x (B', n, Dv), contiguous.

        The cached segments' forward alone, as every step would run it:
        sigma-0 modulation, the video expert (clean tokens lead the video
        stream), and attention among themselves, one unmasked call per
        segment over the keys it sees (text sees text; under the block mask
        the observation sees text and itself), so that only visible pairs
        are computed, as the FLOP count says. The last layer needs only its keys
        and values: its attention output and FFN would feed nothing.
        """
        cfg = self.config
        B = x.shape[0]
        t = self.time_embed(_sinusoid(torch.zeros(B, device=x.device), self.time_freq_dim).to(x.dtype))
        terms = (self.time_proj[0](t).unflatten(-1, (8, x.shape[-1])) + self.scale_ones)[:, None, :6]  # (B', 1, 6, Dv)
        rope = rope_factors(rope)
        blocks = self._clean_blocks()
        gqa = cfg.num_kv_heads != cfg.num_heads
        cache = []
        for i, block in enumerate(self.blocks):
            expert = block.video
            mod = Modulation(terms + expert.modulation, x.shape[1], x.shape[1])
            q, k, v = expert.qkv_heads(x, mod)
            q, k = rotate(q, *rope), rotate(k, *rope)
            # v is a view of the fused QKV output: a copy of its own keeps
            # 1/(Nh/Nkv + 2) of that allocation alive for the chunk, not all of it.
            cache.append((k, v.contiguous()))
            if i + 1 < len(self.blocks):
                qh, kh, vh = (t.transpose(1, 2) for t in (q, k, v))
                outs = [F.scaled_dot_product_attention(qh[:, :, q0:q1], kh[:, :, :n_keys], vh[:, :, :n_keys],
                                                       enable_gqa=gqa) for (q0, q1), n_keys in blocks]
                o = outs[0] if len(outs) == 1 else torch.cat(outs, dim=2)
                x = expert.finish(x, o.transpose(1, 2).flatten(2), mod, text_kv[i][0] if text_kv else None)
        return cache

    def _clean_blocks(self) -> list[tuple[tuple[int, int], int]]:
        """``((row0, row1), n_keys)`` per cached segment: its rows among the cached
        tokens and how many leading cached tokens it sees (each sees the
        cached segments up to and including its own)."""
        cfg = self.config
        lengths, vis = dict(cfg.segments()), cfg.visibility()
        blocks, start = [], 0
        for i, name in enumerate(cfg.cached_segments):
            leading = cfg.cached_segments[:i + 1]
            if set(vis[name]) != set(leading):  # the rule of WAMConfig.visibility; checked, not assumed
                raise AssertionError(f"clean segment {name!r} sees {vis[name]}, expected {leading}")
            stop = start + lengths[name]
            blocks.append(((start, stop), stop))
            start = stop
        return blocks

    def _check_inference(self) -> None:
        if torch.is_grad_enabled() and self.patch_embed.weight.requires_grad:
            raise RuntimeError("JointWAM is an inference model (it updates activations in place, which "
                               "autograd cannot differentiate): call it under torch.no_grad() or "
                               "torch.inference_mode(), or freeze it with requires_grad_(False)")

    def _check_inputs(self, obs, text):
        cfg = self.config
        want = (cfg.tokens_per_frame, cfg.latent_channels)
        if obs.dim() != 3 or tuple(obs.shape[1:]) != want:
            raise ValueError(f"WAMInputs.observation must have shape (B, Ns, C) = (B, {want[0]}, {want[1]}), "
                             f"got {tuple(obs.shape)}")
        # The dtype spelled as ops.dtype_name does; models/ imports nothing from the runtime.
        for name, t in (("observation", obs), ("text", text)):
            if t is not None and not t.is_floating_point():
                raise TypeError(f"WAMInputs.{name} must be a floating-point tensor, "
                                f"got {str(t.dtype).replace('torch.', '')}")
        if cfg.text_mode == "none":
            return
        if text is None:
            raise ValueError(f"text_mode={cfg.text_mode!r} needs WAMInputs.text of shape "
                             f"(B, {cfg.text_tokens}, {cfg.text_dim}), got None")
        if tuple(text.shape) != (obs.shape[0], cfg.text_tokens, cfg.text_dim):
            raise ValueError(f"WAMInputs.text must have shape (B, T, text_dim) = "
                             f"{(obs.shape[0], cfg.text_tokens, cfg.text_dim)}, got {tuple(text.shape)}")

    # -- one denoising step --------------------------------------------------

    def forward_tokens(self, ctx: WAMContext, x_future: torch.Tensor, x_action: torch.Tensor,
                       sigma: torch.Tensor, attend: Callable | None = None):
        """One denoiser forward on a full or packed context.

        Args:
            ctx: from :meth:`prepare`, or its packed version (rope
                rows gathered to the packed sequence). With ``clean_kv`` the
                rope covers the segments that are not cached, and the step
                runs those alone against the cached keys and values.
            x_future: (B', n_fut, C) noisy future tokens (n_fut = F*Ns dense).
            x_action: (B', H, A) noisy actions.
            sigma: (B',) or scalar noise level in [0, 1].
            attend: ``attend(layer, q, k, v) -> (B', Nh, Nq, d)`` with q
                (B', Nh, Nq, d) and k, v (B', Nkv, N, d) (Nq = N less the
                cached clean tokens); ``None`` uses the model's own masked SDPA.

        Returns:
            ``(v_future (B', n_fut, C), v_action (B', H, A))`` in the model dtype.
        """
        cfg = self.config
        B, dtype = ctx.batch, self.patch_embed.weight.dtype
        self._check_inference()
        # Clean tokens whose keys and values are cached run no query (their context entry is None).
        if ctx.observation is None and ctx.clean_kv is None:
            raise ValueError("WAMContext.observation is None but the context caches no keys and values "
                             "(clean_kv is None): build the context with this model's prepare()")
        self._check_step_inputs(B, x_future, x_action, sigma)
        clean = [t for t in (ctx.text_prefix, ctx.observation) if t is not None]
        n_clean = sum(t.shape[1] for t in clean)
        future = self.patch_embed(x_future.to(dtype))
        action = self.action_embed(x_action.to(dtype))
        n_future, n_video = x_future.shape[1], n_clean + x_future.shape[1]
        if cfg.mixture_of_transformers:
            video = torch.cat(clean + [future], dim=1) if clean else future
            streams, clean_tokens = [video, action], [n_clean, 0]
        else:
            streams, clean_tokens = [torch.cat(clean + [future, action], dim=1)], [n_clean]
        if attend is None:
            attend = self._own_attention(n_future, future.device, cached=ctx.clean_kv is not None)

        # Time terms per stream, (B', 2, 8, D): clean (sigma 0) and this step's sigma.
        sigma = torch.as_tensor(sigma, device=future.device, dtype=torch.float32).reshape(-1).expand(B)
        t = self.time_embed(_sinusoid(torch.cat([torch.zeros_like(sigma), sigma * 1000.0]),
                                      self.time_freq_dim).to(dtype))  # (2B', Dv)
        stream_terms, head_mods = [], []
        for proj, x, c in zip(self.time_proj, streams, clean_tokens):
            e = proj(t).unflatten(0, (2, B)).transpose(0, 1).unflatten(-1, (8, x.shape[-1])) + self.scale_ones
            stream_terms.append(e[:, :, :6])
            head_mods.append(Modulation(e[:, :, 6:], c, x.shape[1]))

        rope = rope_factors(ctx.rope)
        for i, block in enumerate(self.blocks):
            kv = ctx.text_kv[i] if ctx.text_kv is not None else None
            cached = ctx.clean_kv[i] if ctx.clean_kv is not None else None
            streams = block(streams, stream_terms, clean_tokens, rope, kv, attend, i, cached)

        outs = [m.affine(norm(x), 1, 0) for norm, x, m in zip(self.head_norms, streams, head_mods)]
        if cfg.mixture_of_transformers:
            video_out, action_out = outs[0], outs[1]
        else:
            video_out, action_out = outs[0][:, :n_video], outs[0][:, n_video:]
        v_future = self.video_head(video_out[:, n_video - n_future:])
        return v_future, self.action_head(action_out)

    def _check_step_inputs(self, B: int, x_future, x_action, sigma) -> None:
        """Shapes of a step's noisy inputs against the context's B' rows and the
        config (host-side shape reads only: free under graphs and compile)."""
        cfg = self.config
        F_, C, H, A = cfg.future_frames, cfg.latent_channels, cfg.action_horizon, cfg.action_dim
        for name, x, want in (("x_future", x_future, f"({B}, F*Ns', {C}) with F = {F_}"),
                              ("x_action", x_action, f"({B}, {H}, {A})")):
            if not isinstance(x, torch.Tensor):
                raise TypeError(f"JointWAM: {name} must be a tensor, got {type(x).__name__}")
            if x.dim() != 3 or x.shape[0] != B:
                raise ValueError(f"JointWAM: {name} must be {want} (B' = the context's rows), got {tuple(x.shape)}")
        n_fut = x_future.shape[1]
        if x_future.shape[2] != C or n_fut < F_ or n_fut % F_:
            raise ValueError(f"JointWAM: x_future must be ({B}, F*Ns', {C}) with F = {F_} and Ns' >= 1 tokens a "
                             f"frame, got {tuple(x_future.shape)}")
        if tuple(x_action.shape[1:]) != (H, A):
            raise ValueError(f"JointWAM: x_action must be ({B}, {H}, {A}), got {tuple(x_action.shape)}")
        if isinstance(sigma, torch.Tensor) and sigma.numel() not in (1, B):
            raise ValueError(f"JointWAM: sigma must be a scalar or ({B},), got shape {tuple(sigma.shape)}")

    def forward(self, inputs: WAMInputs, x_future, x_action, sigma):
        """Dense forward (conditional branch) with the model's own attention."""
        return self.forward_tokens(self.prepare(inputs), x_future, x_action, sigma)

    def _own_attention(self, n_future: int, device, *, cached: bool):
        """SDPA with a boolean (n_q, N) mask built from the visibility rule and the
        lengths: query rows of the segments a step runs (all but the cached
        ones, where ``cached``), key columns of every segment."""
        cfg = self.config
        ns = n_future // cfg.future_frames
        lengths = dict(cfg.segments(ns))
        names = list(lengths)
        queries = [n for n in names if not (cached and n in cfg.cached_segments)]

        def offsets(segments):
            starts = itertools.accumulate((lengths[n] for n in segments), initial=0)
            return {n: (a, a + lengths[n]) for n, a in zip(segments, starts)}
        rows, cols, vis = offsets(queries), offsets(names), cfg.visibility()
        mask = torch.zeros(sum(lengths[n] for n in queries), sum(lengths.values()), dtype=torch.bool, device=device)
        for query in queries:
            for key in vis[query]:
                mask[slice(*rows[query]), slice(*cols[key])] = True
        gqa = cfg.num_kv_heads != cfg.num_heads

        def attend(layer, q, k, v):
            """Masked SDPA over the whole sequence, as the model's plain forward runs it."""
            return F.scaled_dot_product_attention(q, k, v, attn_mask=mask, enable_gqa=gqa)
        return attend
