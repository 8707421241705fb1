"""TwinTowerWAM: a small WAM written independently of the engine, as a user's model would be.

It is the example for bringing your own WAM to Pilot: nothing in this file
knows about the engine; ``sparse_wam_rt/adapters/twin_tower.py`` is all it
takes. Its style differs from :mod:`sparse_wam_rt.models.wam` on purpose:

* the sequence is ordered ``[actions | observation frame | future frames]``;
* the video and action experts are separate classes with different widths;
* RoPE uses complex numbers (``torch.polar``), heads stay after tokens
  (B, N, heads, d) until attention;
* attention is ``F.scaled_dot_product_attention`` with a boolean mask;
  keys/values are repeated for grouped heads before the call;
* every video token gets its own timestep embedding (the observation's is 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

__all__ = ["TwinTowerConfig", "TwinTowerWAM"]


@dataclass
class TwinTowerConfig:
    """Widths, heads, depth, camera views (rows, cols), F frames, H horizon, dims."""

    video_width: int = 48
    action_width: int = 24
    heads: int = 4
    kv_heads: int = 2
    head_dim: int = 12
    depth: int = 3
    views: tuple = ((3, 4), (2, 4))
    frames: int = 3
    horizon: int = 6
    action_dim: int = 3
    latent_dim: int = 6

    @property
    def frame_tokens(self) -> int:
        """Ns."""
        return sum(r * c for r, c in self.views)


def timestep_features(t, dim=64):
    """Sinusoidal features (..., dim) of timesteps t (...,) in [0, 1]."""
    half = dim // 2
    freq = torch.exp(torch.arange(half, device=t.device) * (-math.log(10000.0) / half))
    angle = t.float().unsqueeze(-1) * 1000.0 * freq
    return torch.cat([torch.sin(angle), torch.cos(angle)], dim=-1)


class TimeMLP(nn.Module):
    """Timestep -> ``terms`` modulation vectors of ``width`` (shift/scale/gate terms)."""

    def __init__(self, width, terms):
        super().__init__()
        self.terms = terms
        self.net = nn.Sequential(nn.Linear(64, width), nn.GELU(), nn.Linear(width, terms * width))

    def forward(self, t):
        """t (...,) -> (..., terms, width)."""
        out = self.net(timestep_features(t).to(self.net[0].weight.dtype))  # float32 features, model dtype
        return out.unflatten(-1, (self.terms, -1))


def rotate(x, freqs):
    """x (B, N, h, d) real, freqs (B or 1, N, 1, d/2) complex."""
    xc = torch.view_as_complex(x.float().reshape(*x.shape[:-1], -1, 2))
    return torch.view_as_real(xc * freqs).flatten(-2).type_as(x)


class VideoExpert(nn.Module):
    """One layer's weights for the video tokens (observation and future frames)."""

    def __init__(self, cfg: TwinTowerConfig):
        super().__init__()
        w, h, d = cfg.video_width, cfg.heads, cfg.head_dim
        self.ln1 = nn.LayerNorm(w, elementwise_affine=False)
        self.to_q = nn.Linear(w, h * d)
        self.to_kv = nn.Linear(w, 2 * cfg.kv_heads * d)
        self.q_ln = nn.LayerNorm(d)
        self.k_ln = nn.LayerNorm(d)
        self.proj = nn.Linear(h * d, w)
        self.ln2 = nn.LayerNorm(w, elementwise_affine=False)
        self.mlp = nn.Sequential(nn.Linear(w, 4 * w), nn.GELU(), nn.Linear(4 * w, w))
        self.kv_heads, self.heads, self.d = cfg.kv_heads, h, d

    def qkv(self, x, shift, scale):
        """x (B, Nv, Wv) -> q (B, Nv, h, d), k and v (B, Nv, kv_heads, d), q/k normed."""
        y = self.ln1(x) * (1 + scale) + shift
        q = self.q_ln(self.to_q(y).unflatten(-1, (self.heads, self.d)))
        k, v = self.to_kv(y).unflatten(-1, (2, self.kv_heads, self.d)).unbind(-3)
        return q, self.k_ln(k), v

    def update(self, x, attn, mod):
        """Gated residual updates of x after attention (attn (B, Nv, h*d)), then the MLP."""
        x = x + mod[..., 2, :] * self.proj(attn)
        y = self.ln2(x) * (1 + mod[..., 4, :]) + mod[..., 3, :]
        return x + mod[..., 5, :] * self.mlp(y)


class ActionExpert(nn.Module):
    """One layer's weights for the action tokens (narrower than the video expert)."""

    def __init__(self, cfg: TwinTowerConfig):
        super().__init__()
        w, h, d = cfg.action_width, cfg.heads, cfg.head_dim
        self.norm = nn.LayerNorm(w, elementwise_affine=False)
        self.q = nn.Linear(w, h * d)
        self.k = nn.Linear(w, cfg.kv_heads * d)
        self.v = nn.Linear(w, cfg.kv_heads * d)
        self.qn = nn.LayerNorm(d)
        self.kn = nn.LayerNorm(d)
        self.o = nn.Linear(h * d, w)
        self.norm2 = nn.LayerNorm(w, elementwise_affine=False)
        self.fc1 = nn.Linear(w, 2 * w)
        self.fc2 = nn.Linear(2 * w, w)
        self.heads, self.kv_heads, self.d = h, cfg.kv_heads, d

    def qkv(self, a, shift, scale):
        """a (B, H, Wa) -> q (B, H, h, d), k and v (B, H, kv_heads, d), q/k normed."""
        y = self.norm(a) * (1 + scale) + shift
        q = self.qn(self.q(y).unflatten(-1, (self.heads, self.d)))
        k = self.kn(self.k(y).unflatten(-1, (self.kv_heads, self.d)))
        return q, k, self.v(y).unflatten(-1, (self.kv_heads, self.d))

    def update(self, a, attn, mod):
        """Gated residual updates of a after attention (attn (B, H, h*d)), then the FFN."""
        a = a + mod[..., 2, :] * self.o(attn)
        y = self.norm2(a) * (1 + mod[..., 4, :]) + mod[..., 3, :]
        return a + mod[..., 5, :] * self.fc2(F.gelu(self.fc1(y)))


class JointSelfAttention(nn.Module):
    """Joint attention over [actions | video], boolean mask, repeated kv heads."""

    def __init__(self, cfg: TwinTowerConfig):
        super().__init__()
        self.groups = cfg.heads // cfg.kv_heads

    def forward(self, qa, ka, va, qv, kv, vv, freqs, mask):
        """Per-expert q/k/v (tokens on dim 1) -> attention outputs (B, H, h*d), (B, Nv, h*d)."""
        q = rotate(torch.cat([qa, qv], 1), freqs)
        k = rotate(torch.cat([ka, kv], 1), freqs)
        v = torch.cat([va, vv], 1)
        q, k, v = (t.transpose(1, 2) for t in (q, k, v))
        k = k.repeat_interleave(self.groups, dim=1)
        v = v.repeat_interleave(self.groups, dim=1)
        out = F.scaled_dot_product_attention(q, k, v, attn_mask=mask)
        out = out.transpose(1, 2).flatten(2)
        return out[:, :qa.shape[1]], out[:, qa.shape[1]:]


class TwinLayer(nn.Module):
    """Both experts of one layer around their joint attention."""

    def __init__(self, cfg: TwinTowerConfig):
        super().__init__()
        self.video = VideoExpert(cfg)
        self.action = ActionExpert(cfg)
        self.attn = JointSelfAttention(cfg)
        self.video_mod = nn.Parameter(torch.zeros(6, cfg.video_width))
        self.action_mod = nn.Parameter(torch.zeros(6, cfg.action_width))

    def forward(self, a, v, ea, ev, freqs, mask):
        """(actions (B, H, Wa), video (B, Nv, Wv)) -> the same, one layer on."""
        ma, mv = ea + self.action_mod, ev + self.video_mod
        qa, ka, va = self.action.qkv(a, ma[..., 0, :], ma[..., 1, :])
        qv, kv, vv = self.video.qkv(v, mv[..., 0, :], mv[..., 1, :])
        oa, ov = self.attn(qa, ka, va, qv, kv, vv, freqs, mask)
        return self.action.update(a, oa, ma), self.video.update(v, ov, mv)


class TwinTowerWAM(nn.Module):
    """forward(obs (B, Ns, latent), future (B, F*Ns, latent), actions (B, H, A), t (B,))
    -> (future velocity (B, F*Ns, latent), action velocity (B, H, A))."""

    def __init__(self, cfg: TwinTowerConfig | None = None):
        super().__init__()
        cfg = self.cfg = cfg or TwinTowerConfig()
        self.video_in = nn.Linear(cfg.latent_dim, cfg.video_width)
        self.action_in = nn.Linear(cfg.action_dim, cfg.action_width)
        self.video_time = TimeMLP(cfg.video_width, 6)
        self.action_time = TimeMLP(cfg.action_width, 6)
        self.layers = nn.ModuleList([TwinLayer(cfg) for _ in range(cfg.depth)])
        self.video_out = nn.Sequential(nn.LayerNorm(cfg.video_width), nn.Linear(cfg.video_width, cfg.latent_dim))
        self.action_out = nn.Sequential(nn.LayerNorm(cfg.action_width), nn.Linear(cfg.action_width, cfg.action_dim))

    # positions -----------------------------------------------------------
    def video_grid(self):
        """(frame, row, col) of the observation frame and the F future frames."""
        cells = []
        left = 0
        for rows, cols in self.cfg.views:
            rr = torch.arange(rows).repeat_interleave(cols)
            cc = torch.arange(cols).repeat(rows) + left
            cells.append(torch.stack([rr, cc], -1))
            left += cols
        cells = torch.cat(cells)
        frames = torch.arange(self.cfg.frames + 1).repeat_interleave(len(cells))
        return torch.cat([frames[:, None], cells.repeat(self.cfg.frames + 1, 1)], -1)

    def freqs(self, positions):
        """positions (N, 3) -> complex (N, d/2); axis sections 2:1:1."""
        d2 = self.cfg.head_dim // 2
        split = [d2 - 2 * (d2 // 4), d2 // 4, d2 // 4]
        out = []
        for axis, n in enumerate(split):
            inv = 1.0 / (10000.0 ** (torch.arange(n, dtype=torch.float64) / n))
            out.append(positions[:, axis:axis + 1].double() * inv)
        ang = torch.cat(out, -1)
        return torch.polar(torch.ones_like(ang), ang).to(torch.complex64)

    def joint_freqs(self):
        """Rotary factors of [actions | video]: actions on a 1D line, video in 3D."""
        h = self.cfg.horizon
        act = torch.arange(h)[:, None].expand(h, 3)
        return self.freqs(torch.cat([act, self.video_grid()]))

    def joint_mask(self, n_act, n_obs, n_fut, device=None):
        """bool (N, N), True where a query (row) sees a key (column) of [actions | obs | future]."""
        n = n_act + n_obs + n_fut
        mask = torch.ones(n, n, dtype=torch.bool, device=device)
        mask[n_act:, :n_act] = False                      # video tokens do not see actions
        mask[n_act:n_act + n_obs, n_act + n_obs:] = False  # observation does not see the future
        return mask

    def forward(self, obs, future, actions, t):
        """See the class docstring."""
        B = obs.shape[0]
        video = self.video_in(torch.cat([obs, future], 1))
        a = self.action_in(actions)
        t_video = torch.cat([torch.zeros(B, obs.shape[1], device=t.device), t[:, None].expand(B, future.shape[1])], 1)
        ev = self.video_time(t_video)              # (B, Nv, 6, Wv): per token
        ea = self.action_time(t)[:, None]          # (B, 1, 6, Wa)
        freqs = self.joint_freqs().to(obs.device)[None, :, None]
        mask = self.joint_mask(a.shape[1], obs.shape[1], future.shape[1], obs.device)
        for layer in self.layers:
            a, video = layer(a, video, ea, ev, freqs, mask)
        return self.video_out(video[:, obs.shape[1]:]), self.action_out(a)
