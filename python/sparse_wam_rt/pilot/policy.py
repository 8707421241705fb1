"""The one-line switch: ``policy = sparse_wam_rt.enable(model, config)``."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import torch

from ..adapters.base import WAMAdapter
from .config import PAPER_SETTINGS, SparseConfig
from .engine import ChunkResult, PilotEngine
from .schedule import SamplerConfig

__all__ = ["enable", "SparseWAMPolicy", "PolicyOutput"]


@dataclass
class PolicyOutput:
    """One action chunk.

    Attributes:
        actions: (B, H, A) float32.
        future_latents: (B, F*Ns, C) float32 predicted future latent tokens
            (frame-major).
        selection: (B, F, Kc+Ks) int64 kept positions per frame (sparse), else
            ``None``; with refresh steps (``full_steps`` past 0), the last full
            step's selection.
        chunk: the engine's full :class:`ChunkResult` (scores, records).

    The tensors are made under ``torch.inference_mode()``: read them freely,
    but clone one before updating it in place or using it in autograd.
    """

    actions: torch.Tensor
    future_latents: torch.Tensor
    selection: torch.Tensor | None
    chunk: ChunkResult


class SparseWAMPolicy:
    """A WAM that samples action chunks with Sparse-WAM (or densely, to compare).

    Build it with :func:`enable`. Attributes: ``adapter``, ``config``,
    ``sampler``, ``engine``, ``layout`` (dense), ``packed_layout``.
    """

    def __init__(self, adapter: WAMAdapter, config: SparseConfig, sampler: SamplerConfig):
        self.engine = PilotEngine(adapter, config, sampler)
        self.adapter = adapter
        self.layout, self.packed_layout = self.engine.layout, self.engine.packed_layout

    @property
    def config(self) -> SparseConfig:
        """The engine's :class:`SparseConfig`; assigning one may change ``backend`` and ``keep_scores`` only."""
        return self.engine.config

    @config.setter
    def config(self, new: SparseConfig) -> None:
        self.engine.config = new

    @property
    def sampler(self) -> SamplerConfig:
        """The engine's :class:`SamplerConfig` (fixed)."""
        return self.engine.sampler

    @property
    def model(self) -> torch.nn.Module:
        """The wrapped model."""
        return self.adapter.model

    def sample(self, conditions: Any, *, noise=None, generator: torch.Generator | None = None,
               sparse: bool = True, trace: bool = False) -> PolicyOutput:
        """Samples one action chunk.

        Args:
            conditions: the model's conditions (``WAMInputs`` for the
                reference models), batch B.
            noise: optional initial ``(x_future (B, F*Ns, C), x_action (B, H, A))``.
            generator: CPU generator for the initial noise when ``noise`` is
                None; with neither, torch's global generator draws it, so
                two calls start from different noise.
            sparse: ``False`` runs the dense baseline on the same inputs.
            trace: keep per-step records in ``output.chunk.records``.
        """
        if not isinstance(sparse, bool):
            raise TypeError(f"sample: sparse must be a bool, got {type(sparse).__name__} {sparse!r}")
        with torch.inference_mode():
            chunk = self.engine.run_chunk(conditions, noise, mode="sparse" if sparse else "dense",
                                          generator=generator, trace=trace)
        return PolicyOutput(chunk.actions, chunk.future, chunk.selection, chunk)

    def sample_dense(self, conditions: Any, **kwargs) -> PolicyOutput:
        """``sample(..., sparse=False)``: the dense model, for comparison."""
        return self.sample(conditions, sparse=False, **kwargs)

    def profile_steps(self, conditions: Any, *, noise=None, generator=None) -> ChunkResult:
        """Diagnostics: a dense chunk that profiles *every* step.

        ``result.step_scores[k]`` is step k's (B, L, F, Ns) scores (for the
        cross-step and cross-frame overlaps). Not Pilot's timed path. Scoring
        takes float32, float16 or bfloat16 models, as sparse chunks do.
        """
        with torch.inference_mode():
            return self.engine.run_chunk(conditions, noise, mode="profile", generator=generator)


def _resolve_adapter(model, adapter) -> WAMAdapter:
    if adapter is not None:
        if not isinstance(adapter, WAMAdapter):
            raise TypeError(f"adapter must be a sparse_wam_rt.adapters.WAMAdapter, got {type(adapter).__name__}")
        wrapped = getattr(adapter, "model", None)
        if model is not None and model is not adapter and wrapped is not None and model is not wrapped:
            raise ValueError(f"model ({type(model).__name__}) is not the model that adapter "
                             f"({type(adapter).__name__}) wraps ({type(wrapped).__name__}): the policy would "
                             "run adapter.model; pass the same model to both, or pass the adapter alone")
        return adapter
    if isinstance(model, WAMAdapter):
        return model
    from ..models.wam import JointWAM
    if isinstance(model, JointWAM):
        from ..adapters.joint_wam import JointWAMAdapter
        return JointWAMAdapter(model)
    raise TypeError(f"no adapter for {type(model).__name__}: pass adapter=<a WAMAdapter for your model> "
                    "(see sparse_wam_rt.adapters and adapters/twin_tower.py for an example)")


def enable(model, config: SparseConfig | None = None, *, adapter: WAMAdapter | None = None,
           sampler: SamplerConfig | None = None) -> SparseWAMPolicy:
    """Turns a WAM into a Sparse-WAM policy.

    Args:
        model: a reference :class:`~sparse_wam_rt.models.JointWAM`, any
            model together with ``adapter`` (then it must be the model the
            adapter wraps, ``adapter.model``), or a :class:`WAMAdapter`.
        config: the :class:`SparseConfig`; default for reference models:
            ``SparseConfig.for_preset(model.config.name)``.
        adapter: the model's :class:`WAMAdapter` (not needed for reference models).
        sampler: the :class:`SamplerConfig`; default: the adapter's
            ``sampler_defaults()`` (the backbone's steps, shift, guidance).

    Every setting is validated against the model's layout here, before any
    compute: a value out of range raises ``ValueError`` and a wrong type
    ``TypeError``, each naming the argument with the expected and the actual
    value. Checked later, at each chunk before its compute (the model may be
    moved or cast after ``enable``): the backend against the model's device,
    and, in a sparse chunk, the attention's dtype at the first scored layer
    (the kernels take float32, float16 and bfloat16; a float64 model runs
    dense only).
    """
    adapter = _resolve_adapter(model, adapter)
    if config is None:
        name = getattr(getattr(adapter, "config", None), "name", None)
        if name not in PAPER_SETTINGS:
            raise ValueError(f"config is required for this model (no paper settings for preset {name!r}; "
                             f"known: {list(PAPER_SETTINGS)})")
        config = SparseConfig.for_preset(name)
    if sampler is None:
        sampler = SamplerConfig(**adapter.sampler_defaults())
    return SparseWAMPolicy(adapter, config, sampler)
