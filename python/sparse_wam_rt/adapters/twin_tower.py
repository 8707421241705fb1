"""Adapter for :class:`~sparse_wam_rt.models.twin_tower.TwinTowerWAM` (the bring-your-own-WAM example).

The model's code is untouched. The adapter

1. describes its token layout: ``[actions H | observation Ns | future F*Ns]``
   and the visibility its boolean mask encodes;
2. builds the step-invariant inputs: the complex rotary factors (stored as
   real pairs so the engine can gather them per token) and the observation's
   clean flag, once per device, and the chunk's observation. That makes its
   ``prepare`` capturable (no host-to-device copy after the first call), so
   with CUDA graphs the engine records it too;
3. replays the model's ``forward`` with its own submodules, taking lengths
   from the (possibly packed) tensors, inside an :class:`SdpaRouter`'s route so
   that each layer's ``JointSelfAttention`` SDPA call reaches the engine. The
   router is built once, with the adapter (its hooks stay on the model's
   attention modules, inert outside a route), so compiled steps trace it; they
   come off when the adapter is garbage-collected.
"""

from __future__ import annotations

import torch

from ..models.twin_tower import TwinTowerWAM
from .base import AttentionSpec, TokenContext, TokenTensor, WAMAdapter
from .intercept import SdpaRouter
from .layout import Segment, TokenLayout

__all__ = ["TwinTowerAdapter"]


class TwinTowerAdapter(WAMAdapter):
    """Conditions: the observation frame, a tensor (B, Ns, latent_dim). No guidance."""

    capturable_prepare = True  # the tables below are built once per device, at the first call
    supports_guidance = False  # the observation is its only condition

    def __init__(self, model: TwinTowerWAM):
        if not isinstance(model, TwinTowerWAM):
            raise TypeError(f"model must be a sparse_wam_rt.models.twin_tower.TwinTowerWAM, got {type(model).__name__}")
        self.model = model
        self.cfg = model.cfg
        self._tables: dict = {}  # device -> (rotary factors as real pairs, clean flag)
        self.router = SdpaRouter([layer.attn for layer in model.layers], owner=self)

    def _tables_on(self, device: torch.device):
        """The chunk-invariant tables on ``device``, built at the first call there."""
        if device not in self._tables:
            m, c = self.model, self.cfg
            freqs = torch.view_as_real(m.joint_freqs().to(device))[None]            # (1, N, d/2, 2)
            clean = torch.zeros(1, (c.frames + 1) * c.frame_tokens, 1, device=device)
            clean[:, :c.frame_tokens] = 1.0
            self._tables[device] = (freqs, clean)
        return self._tables[device]

    def layout(self) -> TokenLayout:
        c = self.cfg
        return TokenLayout(
            segments=(Segment("act", c.horizon, "action"), Segment("obs", c.frame_tokens, "context"),
                      Segment("fut", c.frames * c.frame_tokens, "future")),
            future_frames=c.frames, tokens_per_frame=c.frame_tokens,
            visibility={"act": ("act", "obs", "fut"), "obs": ("obs",), "fut": ("obs", "fut")},
            frame_grid=tuple(c.views))

    def attention_spec(self) -> AttentionSpec:
        c = self.cfg
        # The model repeats kv heads before SDPA, so the engine sees Nh key heads.
        return AttentionSpec(c.depth, c.heads, c.heads, c.head_dim)

    def latent_shapes(self):
        return self.cfg.latent_dim, self.cfg.action_dim

    def prepare(self, obs: torch.Tensor, *, unconditional: bool) -> TokenContext:
        if unconditional:
            raise ValueError("TwinTowerWAM has no condition to drop: use guidance_scale=1.0")
        c = self.cfg
        if not isinstance(obs, torch.Tensor):
            raise TypeError(f"obs must be a tensor (B, {c.frame_tokens}, {c.latent_dim}), got {type(obs).__name__}")
        if obs.dim() != 3 or tuple(obs.shape[1:]) != (c.frame_tokens, c.latent_dim):
            raise ValueError(f"obs must have shape (B, {c.frame_tokens}, {c.latent_dim}), got {tuple(obs.shape)}")
        if not obs.is_floating_point():
            raise TypeError(f"obs must be floating, got {obs.dtype}")
        obs = obs.to(device=self.device, dtype=self.dtype)  # the model's own forward would need it there
        freqs, clean = self._tables_on(obs.device)
        return TokenContext(
            tokens={"freqs": TokenTensor(freqs, ("act", "obs", "fut")),
                    "clean": TokenTensor(clean, ("obs", "fut"))},
            extras={"obs": obs}, batch=obs.shape[0])

    def layer_mask(self, n_action: int, n_obs: int, n_future: int, device) -> torch.Tensor | None:
        """The mask handed to the model's layers: ``None``, since the engine
        applies the layout's visibility itself. An adapter that replays a
        model's own masking may return it (say, ``model.joint_mask``); the
        engine then checks it against the declared visibility."""
        return None

    def forward(self, context, x_future, x_action, sigma, attention):
        m = self.model
        obs = context.extras["obs"]
        mask = self.layer_mask(x_action.shape[1], obs.shape[1], x_future.shape[1], obs.device)
        freqs = torch.view_as_complex(context.tokens["freqs"].data)[:, :, None]   # (1|B, N, 1, d/2)
        clean = context.tokens["clean"].data[..., 0]                               # (1|B, Nv)
        # The engine's noisy latents are float32 (the sampler state); the model may run in bf16.
        video = m.video_in(torch.cat([obs, x_future.to(obs.dtype)], 1))
        a = m.action_in(x_action.to(obs.dtype))
        ev = m.video_time(sigma[:, None] * (1 - clean))
        ea = m.action_time(sigma)[:, None]
        with self.router.route(attention):
            for layer in m.layers:
                a, video = layer(a, video, ea, ev, freqs, mask)
        return m.video_out(video[:, obs.shape[1]:]), m.action_out(a)
