"""The adapter protocol: everything the Pilot engine needs to know about a WAM.

A WAM becomes a Sparse-WAM policy through a small adapter that says

1. **the token layout** (``layout()``): which segments the joint attention
   sequence holds, in which order, with F, Ns, H and the visibility rule;
2. **the attention geometry** (``attention_spec()``): layers, query and
   key/value heads, head dimension, softmax scale;
3. **how to tokenise once per chunk** (``prepare()``): step-invariant inputs
   (observation embedding, text K/V, rotary tables, which tokens are clean)
   as a :class:`TokenContext`. Every tensor with a token axis is a
   :class:`TokenTensor` that names the layout segments it covers; the engine
   gathers the kept rows of those once per selection (that is how packed
   sequences get their rotary tables and per-token modulation);
4. **how to run one forward** (``forward()``) on a full *or* packed context
   with the step's noisy latents and sigma, calling the engine's
   ``attention(layer, q, k, v)`` at every joint-attention site. ``q`` is
   (B, Nh, Nq, d) and ``k, v`` are (B, Nkv or Nh, N, d), after the model's
   q/k normalisation and rotary embedding, with tokens in layout order; Nq
   = N but for key-only segments, whose keys and values ``prepare()``
   computed and whose queries a step skips (``TokenLayout.query_total``). The
   engine returns the attention output (B, Nh, Nq, d) computed under the
   layout's visibility (a boolean mask the model passes, say through an
   :class:`~sparse_wam_rt.adapters.SdpaRouter`, is checked against it and
   replaced; a float mask is refused) and, on profiled steps, records the
   log-sum-exp it produced. The sites' heads and head dim must be the
   :class:`AttentionSpec`'s (checked at every call).

The forward must be token-wise except for attention (true of DiT blocks:
norms, projections, modulation, FFNs and heads act per token), and must take
its sequence lengths from the tensors it is given, never from a config: the
packed forward is then the same code on a shorter sequence. Models that call
``torch.nn.functional.scaled_dot_product_attention`` inside attention modules
need no edit: :class:`sparse_wam_rt.adapters.SdpaRouter` intercepts those
calls (see ``adapters/twin_tower.py`` for a complete example).

Latents travel as tokens: future latents (B, F*Ns, C) frame-major in layout
order, actions (B, H, A).
"""

from __future__ import annotations

import abc
import math
import numbers
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping

import torch

from .layout import TokenLayout

__all__ = ["AttentionSpec", "TokenTensor", "TokenContext", "WAMAdapter", "AttentionFn"]

#: ``attention(layer, q, k, v, scale=None) -> out``: the engine's side of an attention site.
AttentionFn = Callable[..., torch.Tensor]


@dataclass(frozen=True)
class AttentionSpec:
    """Geometry of the joint attention.

    Attributes:
        num_layers: L, joint-attention sites per forward (one per layer).
        num_heads: Nh query heads.
        num_kv_heads: Nkv key/value heads (GQA: query head h reads kv head
            ``h // (Nh // Nkv)``); equal to Nh without GQA.
        head_dim: d.
        scale: softmax scale; ``None`` means ``d ** -0.5``. It is used where
            a site calls ``attention`` without a scale of its own; a site that
            passes one (an :class:`SdpaRouter` always passes the model's, as
            SDPA would use it) must agree with it when it is set.
    """

    num_layers: int
    num_heads: int
    num_kv_heads: int
    head_dim: int
    scale: float | None = None

    def __post_init__(self):
        for name in ("num_layers", "num_heads", "num_kv_heads", "head_dim"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"AttentionSpec.{name} must be a positive int, got {v!r}")
        if self.scale is not None:
            s = self.scale
            if isinstance(s, torch.Tensor):
                value = float(s) if s.dim() == 0 and s.is_floating_point() else None
            else:  # any real number (numpy scalars too), not a bool or a string
                value = float(s) if isinstance(s, numbers.Real) and not isinstance(s, bool) else None
            if value is None or not (math.isfinite(value) and value > 0):
                raise ValueError(f"AttentionSpec.scale must be None or a finite float > 0, got {self.scale!r}")
        if self.num_heads % self.num_kv_heads:
            raise ValueError(f"AttentionSpec: num_heads={self.num_heads} must be a multiple of "
                             f"num_kv_heads={self.num_kv_heads}")

    @property
    def softmax_scale(self) -> float:
        """The scale actually used: ``scale`` or ``d ** -0.5``."""
        return float(self.head_dim ** -0.5 if self.scale is None else self.scale)


@dataclass
class TokenTensor:
    """A tensor with a token axis (dim 1) covering consecutive layout segments.

    Attributes:
        data: floating tensor (1 or B', n, ...), where n is the total length
            of ``span``. A leading 1 broadcasts over the batch (e.g. rotary
            tables); packing keeps it at 1 where every row keeps the same
            positions (one sample; its guidance branches share the selection)
            and otherwise expands it to one row per forward row, so the model
            must accept a per-row table of the same rank. Encode masks as
            0/1 floats.
        span: names of the segments covered, consecutive, in sequence order.
            It may cover key-only segments (their rows are kept whole, like
            any context segment's); the model must not run their queries.
    """

    data: torch.Tensor
    span: tuple[str, ...]

    def __post_init__(self):
        if isinstance(self.span, str):  # tuple("fut") would be ('f', 'u', 't')
            raise TypeError(f"TokenTensor.span must be a tuple of segment names, got the string {self.span!r}; "
                            f"write ({self.span!r},)")


@dataclass
class TokenContext:
    """Step-invariant inputs of one action chunk (full or packed).

    Attributes:
        tokens: per-token tensors the engine gathers when it packs.
        extras: anything else the forward needs, passed through unchanged
            (tensors without a token axis over the future segment, lists,
            ``None``). Values that are not tensors are baked into compiled
            and recorded steps: ones that change per chunk must be tensors
            there (the engine raises, naming the value, if one changes).
        batch: B', rows per forward: B, or 2B when the unconditional branch
            of classifier-free guidance is batched behind the conditional one.
    """

    tokens: Mapping[str, TokenTensor]
    extras: Mapping[str, Any] = field(default_factory=dict)
    batch: int = 1


class WAMAdapter(abc.ABC):
    """Describe a WAM to the engine (see the module docstring for the contract).

    Subclasses set ``self.model`` (the ``nn.Module``) and implement the four
    abstract methods and :meth:`latent_shapes` (which the engine needs to draw
    noise); the other methods have defaults. ``enable(model, config,
    adapter=MyAdapter(model))`` (or ``enable(MyAdapter(model), config)``)
    runs a model through it.

    The engine cannot see how a model orders its tokens: the layout and the
    spans of :meth:`prepare`'s tensors are its only description of them. A
    model that passes its own boolean ``attn_mask`` through an
    :class:`SdpaRouter` gets it compared with the layout's visibility, which
    catches a layout that does not match; without one, test the adapter as
    the tests do: with ``core + anchors = Ns`` a sparse chunk equals the
    dense one, and the dense chunk should equal the model's own sampler.
    """

    model: torch.nn.Module

    #: Whether :meth:`prepare` may be recorded as a CUDA graph: a fixed-shape
    #: function of the condition tensors (moved to the model's device first)
    #: with no host synchronisation and no host-to-device copy after its first
    #: call. Then a graphs backend records it once and replays it per chunk:
    #: the chunk's context lives once, as that graph's outputs, which the
    #: steps' graphs read in place. Otherwise each chunk builds its context
    #: eagerly and copies it into the steps' static buffers, and both copies
    #: are alive through the chunk (at fastwam-joint, 360 MiB of text K/V).
    #: The conditions' non-tensor values are part of what is recorded: each
    #: new value records a graph of its own, so pass per-chunk values as tensors.
    capturable_prepare: bool = False

    #: Whether :meth:`prepare` can build an unconditional branch (a condition
    #: to drop), which classifier-free guidance (``guidance_scale != 1``) needs;
    #: the engine refuses guidance for an adapter without one, before any compute.
    supports_guidance: bool = True

    @abc.abstractmethod
    def layout(self) -> TokenLayout:
        """The full (dense) token layout of one forward."""

    @abc.abstractmethod
    def attention_spec(self) -> AttentionSpec:
        """Layers, heads and head dimension of the joint attention."""

    @abc.abstractmethod
    def prepare(self, conditions: Any, *, unconditional: bool) -> TokenContext:
        """Tokenise one chunk's conditions over the full layout.

        Args:
            conditions: the model's own condition object (observation, text...).
            unconditional: also build the unconditional branch and batch it
                *behind* the conditional one (rows ``B..2B-1``).

        Returns:
            A :class:`TokenContext` with ``batch`` = B or 2B.
        """

    @abc.abstractmethod
    def forward(self, context: TokenContext, x_future: torch.Tensor, x_action: torch.Tensor,
                sigma: torch.Tensor, attention: AttentionFn) -> tuple[torch.Tensor, torch.Tensor]:
        """One denoiser forward on a full or packed context.

        Args:
            context: from :meth:`prepare`, possibly packed by the engine.
            x_future: (B', n_fut, C) float32 noisy future tokens, n_fut =
                F*Ns or F*K; float32 whatever the model's dtype (the sampler
                state), so cast it to the model's dtype where they meet.
            x_action: (B', H, A) float32 noisy actions (likewise).
            sigma: (B',) float32 noise level in [0, 1].
            attention: call ``attention(layer, q, k, v)`` at each joint site.

        Returns:
            ``(v_future (B', n_fut, C), v_action (B', H, A))`` flow-matching
            velocities (any floating dtype).
        """

    # -- defaults ------------------------------------------------------------

    def latent_shapes(self) -> tuple[int, int]:
        """``(C, A)``: channels per future latent token and action dimension."""
        raise NotImplementedError(f"{type(self).__name__} must implement latent_shapes()")

    def batch_size(self, conditions: Any) -> int:
        """B of a condition object (default: dim 0 of the tensor itself, or of
        the first tensor among a mapping's values, a tuple's or list's
        elements, or an object's attributes)."""
        if isinstance(conditions, torch.Tensor):
            return conditions.shape[0]
        if isinstance(conditions, Mapping):
            values = conditions.values()
        elif isinstance(conditions, (tuple, list)):
            values = conditions
        elif hasattr(conditions, "__dict__"):
            values = vars(conditions).values()
        else:
            values = ()
        for v in values:
            if isinstance(v, torch.Tensor):
                return v.shape[0]
        raise TypeError(f"cannot infer the batch size of {type(conditions).__name__}: override batch_size()")

    def sampler_defaults(self) -> dict:
        """Default sampler settings (``num_steps``, ``shift``, ``guidance_scale``),
        as keyword arguments of :class:`~sparse_wam_rt.pilot.SamplerConfig`;
        by default none, so ``SamplerConfig()``'s (10 steps, shift 5, no guidance)."""
        return {}

    @property
    def device(self) -> torch.device:
        """Device of the model's first parameter."""
        return next(self.model.parameters()).device

    @property
    def dtype(self) -> torch.dtype:
        """Dtype of the model's first parameter."""
        return next(self.model.parameters()).dtype
