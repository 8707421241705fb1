"""Model presets with the shapes of the paper's backbones (ALGORITHM.md section 6).

Each preset's ``notes`` say which dimensions are public and which are
assumed. ``tiny`` is small enough for the CPU demo; :func:`scaled_down` makes
a CPU-sized copy of any preset that keeps its structure (MoT or not, GQA
ratio, mask, text mode, guidance, F, H and G, number of camera views).
"""

from __future__ import annotations

import torch

from ..fields import int_arg
from .wam import JointWAM, WAMConfig, WAMInputs

__all__ = ["PRESETS", "preset_names", "get_preset", "build_model", "scaled_down", "example_inputs"]

PRESETS: dict[str, WAMConfig] = {
    "fastwam-joint": WAMConfig(
        name="fastwam-joint", num_layers=30,
        video_hidden=3072, action_hidden=1024, num_heads=24, num_kv_heads=24, head_dim=128,
        video_ffn=14336, action_ffn=4096, ffn_activation="gelu", mixture_of_transformers=True,
        frame_grid=((7, 7), (7, 7)), future_frames=2, action_horizon=32, action_dim=7,
        latent_channels=192, text_mode="cross", text_tokens=512, text_dim=4096,
        attention_mask="fastwam", cache_clean_kv=True, num_steps=10, shift=5.0, guidance_scale=1.0,
        notes=("Public: 30 layers; Wan2.2-TI2V-5B video expert (hidden 3072, 24x128 heads, FFN 14336); "
               "action expert hidden 1024 attending in the same 24x128 head space; joint attention over "
               "[first latent frame clean, future frames | actions] with the FastWAM block mask; 3D/1D "
               "RoPE; text by per-expert cross-attention (umT5: 512 tokens x 4096); 2 views, Ns = 98, "
               "F = 2, H = 32; flow matching, shift 5, 10 steps, guidance 1. Assumed: 7x7 tokens per "
               "view, action FFN 4096, action dim 7, 192 channels per latent token (48-channel Wan2.2 "
               "latent, 2x2 patches), no GQA. The clean first frame's keys and values are computed once "
               "per chunk (cache_clean_kv: exact under the block mask; both policies).")),
    "cosmos3-edge": WAMConfig(
        name="cosmos3-edge", num_layers=28,
        video_hidden=2048, action_hidden=2048, num_heads=16, num_kv_heads=8, head_dim=128,
        video_ffn=6144, action_ffn=6144, ffn_activation="swiglu", mixture_of_transformers=False,
        frame_grid=((14, 14), (8, 9), (8, 9)), future_frames=8, action_horizon=32, action_dim=7,
        latent_channels=64, text_mode="prefix", text_tokens=64, text_dim=2048,
        attention_mask="full", num_steps=4, shift=5.0, guidance_scale=3.0,
        notes=("Public: 28 layers, a 2B-class dense backbone; 3 views (one wrist, two smaller "
               "third-person), Ns = 340, F = 8, H = 32; generation tokens (video then action) attend to "
               "a text prefix plus themselves; 4 steps, guidance 3, shift 5. Assumed: Qwen3-1.7B-like "
               "dims (hidden 2048, 16 query / 8 kv heads of 128, SwiGLU FFN 6144), views 14x14 + 2 x "
               "8x9 tokens, 64 text tokens, 64 channels per latent token, action dim 7, 3D RoPE for "
               "video (mRoPE-like) and 1D for text and actions.")),
    "cosmos3-nano": WAMConfig(
        name="cosmos3-nano", num_layers=36,
        video_hidden=4096, action_hidden=4096, num_heads=32, num_kv_heads=8, head_dim=128,
        video_ffn=12288, action_ffn=12288, ffn_activation="swiglu", mixture_of_transformers=False,
        frame_grid=((12, 16), (7, 12), (7, 12)), future_frames=8, action_horizon=32, action_dim=7,
        latent_channels=64, text_mode="prefix", text_tokens=64, text_dim=4096,
        attention_mask="full", num_steps=4, shift=5.0, guidance_scale=3.0,
        notes=("Public: 36 layers, hidden 4096, 32 query heads, 8 kv heads (GQA), head dim 128, "
               "mRoPE; 3 views, Ns = 360, F = 8, H = 32; text prefix; 4 steps, guidance 3, shift 5. "
               "Assumed: SwiGLU FFN 12288 (Qwen3-8B-like), views 12x16 + 2 x 7x12 tokens, 64 text "
               "tokens, 64 channels per latent token, action dim 7.")),
    "tiny": WAMConfig(
        name="tiny", num_layers=4,
        video_hidden=128, action_hidden=64, num_heads=4, num_kv_heads=2, head_dim=32,
        video_ffn=512, action_ffn=256, ffn_activation="gelu", mixture_of_transformers=True,
        frame_grid=((6, 8), (6, 8)), future_frames=2, action_horizon=16, action_dim=4,
        latent_channels=16, text_mode="cross", text_tokens=8, text_dim=32,
        attention_mask="fastwam", num_steps=4, shift=5.0, guidance_scale=2.0,
        notes=("CPU-sized FastWAM-like model exercising every option the engine cares about: MoT "
               "(128/64 hidden), GQA (4 query / 2 kv heads), block mask, text cross-attention, "
               "guidance 2 (batched branches), 2 views of 6x8 tokens (Ns = 96), F = 2, H = 16 (G = 8).")),
}


def preset_names() -> tuple[str, ...]:
    """Names of the presets."""
    return tuple(PRESETS)


def get_preset(name: str) -> WAMConfig:
    """The :class:`WAMConfig` of a preset; a clear error for an unknown name."""
    if not isinstance(name, str):
        raise TypeError(f"a preset name must be a str, got {type(name).__name__} {name!r}")
    if name not in PRESETS:
        raise ValueError(f"unknown preset {name!r}; expected one of {list(PRESETS)}")
    return PRESETS[name]


def _config_of(preset) -> WAMConfig:
    """A preset name's config, or the config itself."""
    if isinstance(preset, WAMConfig):
        return preset
    if isinstance(preset, str):
        return get_preset(preset)
    raise TypeError(f"expected a preset name or a WAMConfig, got {type(preset).__name__}")


def build_model(preset: str | WAMConfig, *, seed: int = 0, device=None, dtype=None) -> JointWAM:
    """A :class:`JointWAM` with seeded random weights, in eval mode.

    The weights are drawn directly on ``device`` (a full-size preset never
    has to fit in host memory) in float32, then cast to ``dtype``. The same
    seed gives the same weights on the same device type. On a GPU they are
    then moved into one allocation per dtype (:func:`_compact`), as a
    checkpoint loaded in ``dtype`` would lie.
    """
    config = _config_of(preset)
    seed = int_arg("seed", seed, 0)
    device = torch.device(device) if device is not None else torch.device("cpu")
    devices = [device.index or 0] if device.type == "cuda" else []
    with torch.random.fork_rng(devices=devices, device_type=device.type if devices else "cuda"):
        torch.manual_seed(seed)
        with device:
            model = JointWAM(config)
    model = model.to(dtype=dtype).eval()
    if device.type == "cuda":
        _compact(model)
        torch.cuda.empty_cache()  # the old blocks' segments, now free, back to the device
    return model


def _compact(model: torch.nn.Module, align: int = 256) -> None:
    """Moves every parameter and buffer into one new allocation per dtype.

    Casting weights drawn in float32 frees each float32 block between the
    cast ones; the caching allocator keeps those holes reserved in
    partly-used segments (1.6 GiB at fastwam-joint, H200 run r), where later
    small tensors land for free: a benchmark would then read a footprint no
    checkpoint-loaded model has. Each tensor starts on an ``align``-byte
    boundary; values, shapes and dtypes are unchanged.
    """
    tensors = {}
    for t in [*model.parameters(), *model.buffers()]:
        tensors.setdefault(id(t), t)
    groups: dict = {}
    for t in tensors.values():
        groups.setdefault(t.dtype, []).append(t)
    for dtype, group in groups.items():
        step = max(1, align // torch.empty((), dtype=dtype).element_size())
        offsets, total = [], 0
        for t in group:
            offsets.append(total)
            total += -(-t.numel() // step) * step
        flat = torch.empty(total, dtype=dtype, device=group[0].device)
        for t, o in zip(group, offsets):
            view = flat[o:o + t.numel()].view(t.shape)
            view.copy_(t)
            t.data = view


def _shrink(n: int, factor: int) -> int:
    return max(2, -(-n // factor))


def scaled_down(preset: str | WAMConfig, *, num_layers: int = 2, hidden: int = 64, head_dim: int = 16,
                grid_factor: int = 4, text_tokens: int = 6) -> WAMConfig:
    """A CPU-sized copy with the same structure.

    Kept: MoT or not, GQA ratio Nh/Nkv, attention mask, clean K/V caching,
    text mode, guidance, F, H (hence G), camera views, FFN activation, sampler. Reduced: layers,
    hidden sizes (with MoT the action expert keeps its ratio to the video
    expert, but is at least 16 wide), head dim, tokens per view (each side
    divided by ``grid_factor`` >= 1, rounded up, at least 2), text length and
    width (16). Set: latent channels 8, action dim 4, FFNs twice the hidden size.
    """
    cfg = _config_of(preset)
    grid_factor = int_arg("grid_factor", grid_factor, 1)
    ratio = cfg.num_heads // cfg.num_kv_heads
    kv_heads = max(1, 4 // ratio)
    action_hidden = hidden if not cfg.mixture_of_transformers else max(16, hidden * cfg.action_hidden // cfg.video_hidden)
    return cfg.replace(
        name=f"{cfg.name}-scaled", num_layers=num_layers, video_hidden=hidden, action_hidden=action_hidden,
        num_heads=kv_heads * ratio, num_kv_heads=kv_heads, head_dim=head_dim,
        video_ffn=2 * hidden, action_ffn=2 * action_hidden,
        frame_grid=tuple((_shrink(r, grid_factor), _shrink(c, grid_factor)) for r, c in cfg.frame_grid),
        latent_channels=8, action_dim=4,
        text_tokens=text_tokens if cfg.text_mode != "none" else 0,
        text_dim=16 if cfg.text_mode != "none" else 0,
        notes=f"scaled-down copy of {cfg.name} for CPU tests")


def example_inputs(config: str | WAMConfig, batch: int = 1, *, generator: torch.Generator | None = None,
                   device=None) -> WAMInputs:
    """Random conditions: observation (B, Ns, C) and, if used, text (B, T, text_dim),
    for a preset's name or a config, batch B >= 0.

    Drawn on the CPU from ``generator`` (torch's global generator when None,
    so pass a seeded one for repeatable inputs), then moved to ``device``
    (float32).
    """
    config = _config_of(config)
    batch = int_arg("batch", batch, 0)
    obs = torch.randn(batch, config.tokens_per_frame, config.latent_channels, generator=generator)
    text = None
    if config.text_mode != "none":
        text = torch.randn(batch, config.text_tokens, config.text_dim, generator=generator).to(device)
    return WAMInputs(observation=obs.to(device), text=text)
