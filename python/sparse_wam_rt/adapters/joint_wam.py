"""The adapter of the reference :class:`~sparse_wam_rt.models.JointWAM`.

The model already splits its forward into ``prepare`` (once per chunk) and
``forward_tokens`` (one step, lengths from its inputs, attention through an
``attend(layer, q, k, v)`` argument), so the adapter only translates between
its :class:`~sparse_wam_rt.models.WAMContext` and the engine's
:class:`TokenContext`: the rotary table is the per-token tensor the engine
packs; everything else passes through. With ``cache_clean_kv`` the cached
segments (``WAMConfig.cached_segments``) are key-only in the layout (their
keys and values are computed by ``prepare``), and the rotary table covers
the other segments.
"""

from __future__ import annotations

from ..models.wam import JointWAM, WAMContext, WAMInputs
from .base import AttentionSpec, TokenContext, TokenTensor, WAMAdapter
from .layout import Segment, TokenLayout

__all__ = ["JointWAMAdapter"]

_ROLES = {"text": "context", "obs": "context", "future": "future", "action": "action"}


class JointWAMAdapter(WAMAdapter):
    """Adapter for :class:`JointWAM` (conditions: :class:`WAMInputs`)."""

    #: JointWAM.prepare is projections and concatenations on the device; its
    #: rotary table is built once per device and dtype, at the first (eager) call.
    capturable_prepare = True

    def __init__(self, model: JointWAM):
        if not isinstance(model, JointWAM):
            raise TypeError(f"JointWAMAdapter needs a JointWAM, got {type(model).__name__}")
        self.model = model
        self.config = model.config
        # With no text there is no condition to drop: both branches would be the same forward.
        self.supports_guidance = model.config.text_mode != "none"

    def layout(self) -> TokenLayout:
        cfg = self.config
        segments = tuple(Segment(name, n, _ROLES[name], key_only=name in cfg.cached_segments)
                         for name, n in cfg.segments())
        return TokenLayout(segments, cfg.future_frames, cfg.tokens_per_frame, cfg.visibility(), cfg.frame_grid)

    def attention_spec(self) -> AttentionSpec:
        cfg = self.config
        return AttentionSpec(cfg.num_layers, cfg.num_heads, cfg.num_kv_heads, cfg.head_dim)

    def latent_shapes(self) -> tuple[int, int]:
        return self.config.latent_channels, self.config.action_dim

    def batch_size(self, conditions: WAMInputs) -> int:
        if not isinstance(conditions, WAMInputs):
            raise TypeError(f"conditions must be WAMInputs, got {type(conditions).__name__}")
        return conditions.observation.shape[0]

    def sampler_defaults(self) -> dict:
        cfg = self.config
        return dict(num_steps=cfg.num_steps, shift=cfg.shift, guidance_scale=cfg.guidance_scale)

    def prepare(self, conditions: WAMInputs, *, unconditional: bool) -> TokenContext:
        ctx = self.model.prepare(conditions, unconditional=unconditional)
        cfg = self.config
        computed = tuple(name for name, _ in cfg.segments() if name not in cfg.cached_segments)
        return TokenContext(
            tokens={"rope": TokenTensor(ctx.rope, computed)},
            extras={"observation": ctx.observation, "text_prefix": ctx.text_prefix, "text_kv": ctx.text_kv,
                    "clean_kv": ctx.clean_kv},
            batch=ctx.batch)

    def forward(self, context, x_future, x_action, sigma, attention):
        e = context.extras
        ctx = WAMContext(rope=context.tokens["rope"].data, observation=e["observation"],
                         text_prefix=e["text_prefix"], text_kv=e["text_kv"], batch=context.batch,
                         clean_kv=e["clean_kv"])
        return self.model.forward_tokens(ctx, x_future, x_action, sigma, attend=attention)
