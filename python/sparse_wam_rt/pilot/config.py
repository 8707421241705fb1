"""Sparse-WAM settings: budgets, layer and anchor rules, query weights, schedule."""

from __future__ import annotations

from dataclasses import dataclass, fields, replace

import torch

from .. import ops
from ..adapters.layout import TokenLayout
from ..fields import int_field, is_int, real_field
from .graphs import BACKENDS

__all__ = ["SparseConfig", "PAPER_SETTINGS", "AUTO_SCORING_GROUP_BYTES", "AUTO_SCORING_GROUP_LAYER_BYTES",
           "scoring_groups"]

#: ``scoring_group_bytes=None`` with CUDA graphs: layers whose future keys are
#: at most AUTO_SCORING_GROUP_LAYER_BYTES each are scored together until their
#: keys reach AUTO_SCORING_GROUP_BYTES. The launch reads the layers' keys
#: concatenated, a copy of them, which pays only where one layer's launch
#: leaves most of the GPU idle: fastwam-joint's 1.2 MB of keys a layer at
#: batch 1 (14 thread blocks; seven layers a launch cut Pilot's chunk work
#: from 263.1 to 144.8 us on an H100, bench/results/RESULTS_LOG.md), not Cosmos' 5.6 MB
#: (176 blocks at batch 1, about as long as the copy that pairing two would
#: add). The limits count the conditional rows' keys, so they scale with B.
AUTO_SCORING_GROUP_BYTES = 8 << 20
AUTO_SCORING_GROUP_LAYER_BYTES = 2 << 20


def scoring_groups(scoring_group_bytes: int | None, backend: str) -> tuple[int, int | None]:
    """``(group_bytes, layer_bytes)`` of the full steps' scoring on ``backend``
    (a resolved backend name) for a ``SparseConfig.scoring_group_bytes``
    setting: layers of at most ``layer_bytes`` of future keys (``None``: any)
    are scored together until their keys reach ``group_bytes``."""
    if backend not in BACKENDS or backend == "auto":
        raise ValueError(f"scoring_groups needs a resolved backend, one of {BACKENDS[1:]}, "
                         f"got {backend!r}")
    if scoring_group_bytes is not None:
        return scoring_group_bytes, None
    if "graphs" in backend:
        return AUTO_SCORING_GROUP_BYTES, AUTO_SCORING_GROUP_LAYER_BYTES
    return 0, None

#: The paper's defaults per backbone (Table "Backbone and default Sparse-WAM
#: configurations"): core tokens Kc and shared anchors Ks per frame, six
#: informative layers, CV penalty 1, central query weights, one full step.
PAPER_SETTINGS = {
    "cosmos3-nano": dict(core=80, anchors=104),
    "cosmos3-edge": dict(core=80, anchors=104),
    "fastwam-joint": dict(core=19, anchors=12),
    # Not in the paper: a third of the tiny preset's 96 tokens per frame.
    "tiny": dict(core=20, anchors=12, informative_layers=2),
}


def _checked_query_weights(w: torch.Tensor) -> torch.Tensor:
    """A tensor ``query_weights`` setting checked and frozen: a CPU float32 copy
    (later in-place changes to the caller's tensor do not reach the config)."""
    if w.is_meta:
        raise ValueError("SparseConfig.query_weights is a meta tensor: it needs values")
    if w.dtype == torch.bool or w.is_complex():
        raise TypeError(f"SparseConfig.query_weights must be a real floating or integer tensor, got "
                        f"{ops.dtype_name(w.dtype)}")
    if w.dim() not in (1, 2) or w.numel() == 0:
        raise ValueError(f"SparseConfig.query_weights must have shape (G,) or (F, G) with G >= 1, got "
                         f"{tuple(w.shape)}")
    w = w.detach().to("cpu", torch.float32, copy=True)
    rows = w if w.dim() == 2 else w[None]
    if not bool(torch.isfinite(w).all()) or bool((w < 0).any()) or bool((rows.sum(1) <= 0).any()):
        raise ValueError("SparseConfig.query_weights must be finite, non-negative, and every row "
                         "must have a positive sum")
    return w


def setting_value(v):
    """A SparseConfig field's value as a comparable, hashable plain value: a
    tensor (``query_weights``) by shape and values, anything else as it is."""
    return ("tensor", tuple(v.shape), tuple(v.flatten().tolist())) if isinstance(v, torch.Tensor) else v


@dataclass(frozen=True, eq=False)
class SparseConfig:
    """How Pilot selects and reuses tokens (ALGORITHM.md sections 1-4).

    Attributes:
        core: Kc, frame-specific core tokens per frame (>= 0).
        anchors: Ks, shared anchor positions per frame (>= 0); Kc + Ks must
            be in [1, Ns].
        informative_layers: K_layer, layers of largest quality for core scores.
        cv_penalty: lambda of the anchor key ``mu / (1 + lambda * CV)``.
        query_weights: ``"central"`` (default), ``"uniform"``, or a tensor of
            G weights (shared by every frame) or (F, G); rows are normalised.
            A tensor is checked (finite, non-negative, each row a positive
            sum) and stored as a CPU float32 copy; configs compare and hash
            it by value.
        full_steps: denoising steps that run dense and refresh the selection
            and the velocity cache; must contain 0. Default ``(0,)``.
        backend: how fixed-shape steps execute, for the sparse steps and the
            dense baseline alike: ``"eager"``, ``"graphs"`` (CUDA graphs),
            ``"compile"`` (``torch.compile(fullgraph=True)``),
            ``"compile+graphs"``, or ``"auto"`` (default: on a GPU
            compile+graphs, the fastest measured, with CUDA graphs alone for
            any step that fails to compile, and a warning; eager on the CPU,
            where compiling costs more than short runs gain). Compiling takes
            a minute or more per step shape at the first chunk.
        keep_scores: whether a sparse chunk returns its scores (B, L, F, Ns)
            (``ChunkResult.scores``; the selection is always returned).
            ``None`` (default): where that costs no memory, i.e. when no CUDA
            graphs record the steps; with graphs, the selection is made
            inside the full step's graph and the scores are scratch of its
            pool. ``True``: always (with graphs one (B, L, F, Ns) float32
            buffer is kept, and each chunk's scores copied out of it);
            ``False``: never.
        scoring_group_bytes: on full steps, score consecutive layers in one
            launch until their future keys reach this many bytes (0: one
            launch per layer). Where one layer's scoring leaves most of the
            GPU idle (fastwam-joint: 1.2 MB of keys, 14 thread blocks a
            layer), fewer, fuller launches shorten the chunk's profiling; the
            price is the pending layers' keys (and the key tensors they are
            views of) held until their launch, up to about this many bytes
            more at the full step's peak (twice that with the concatenated
            copy the launch reads). ``None`` (default): when CUDA graphs
            record the steps, layers of at most
            :data:`AUTO_SCORING_GROUP_LAYER_BYTES` of keys are grouped up to
            :data:`AUTO_SCORING_GROUP_BYTES`; the held keys are then scratch
            of the graph's pool, so replayed chunks peak where ungrouped
            ones do, and only a chunk that records graphs (the first, or
            one with a new shape) peaks higher (fastwam-joint at batch 1:
            about +20 MiB of 13.1 GiB). Without graphs, one launch per
            layer. The limits count the conditional rows' keys, which grow
            with the batch (fastwam-joint: 1.2 MB a layer at batch 1,
            grouped; 2.4 MB at batch 2, not). The scores and the selection
            are the same either way.

    Integer and float fields accept any ``numbers.Integral`` / ``numbers.Real``
    (NumPy scalars included, not bool) and store plain Python numbers. A field
    of the wrong type raises ``TypeError``, a value out of range ``ValueError``,
    each naming the field.
    """

    core: int
    anchors: int
    informative_layers: int = 6
    cv_penalty: float = 1.0
    query_weights: object = "central"
    full_steps: tuple[int, ...] = (0,)
    backend: str = "auto"
    keep_scores: bool | None = None
    scoring_group_bytes: int | None = None

    def __post_init__(self):
        def put(name, value):  # frozen: fields are normalised through object.__setattr__
            object.__setattr__(self, name, value)

        put("core", int_field("SparseConfig", "core", self.core, 0))
        put("anchors", int_field("SparseConfig", "anchors", self.anchors, 0))
        if self.core + self.anchors < 1:
            raise ValueError(f"SparseConfig: core + anchors must be >= 1 token per frame, "
                             f"got {self.core} + {self.anchors}")
        put("informative_layers", int_field("SparseConfig", "informative_layers", self.informative_layers))
        put("cv_penalty", real_field("SparseConfig", "cv_penalty", self.cv_penalty, 0.0))
        if isinstance(self.query_weights, str):
            if self.query_weights not in ("central", "uniform"):
                raise ValueError(f"SparseConfig.query_weights must be 'central', 'uniform' or a tensor, "
                                 f"got {self.query_weights!r}")
        elif isinstance(self.query_weights, torch.Tensor):
            put("query_weights", _checked_query_weights(self.query_weights))
        else:
            raise TypeError(f"SparseConfig.query_weights must be a str or a tensor, got "
                            f"{type(self.query_weights).__name__}")
        if isinstance(self.full_steps, (str, bytes)):
            raise TypeError(f"SparseConfig.full_steps must be a sequence of step indices, e.g. (0,), "
                            f"got {self.full_steps!r}")
        try:
            steps = tuple(self.full_steps)
        except TypeError:
            raise TypeError(f"SparseConfig.full_steps must be a sequence of step indices, e.g. (0,), "
                            f"got {self.full_steps!r}") from None
        if not steps or any(not is_int(s) or s < 0 for s in steps):
            raise ValueError(f"SparseConfig.full_steps must be non-negative ints, got {self.full_steps!r}")
        steps = tuple(int(s) for s in steps)
        if 0 not in steps:
            raise ValueError(f"SparseConfig.full_steps must contain step 0 (the first step builds the "
                             f"selection), got {steps}")
        object.__setattr__(self, "full_steps", tuple(sorted(set(steps))))
        if self.backend not in BACKENDS:
            raise ValueError(f"SparseConfig.backend must be one of {BACKENDS}, got {self.backend!r}")
        if self.keep_scores is not None and not isinstance(self.keep_scores, bool):
            raise TypeError(f"SparseConfig.keep_scores must be None, True or False, got {self.keep_scores!r}")
        if self.scoring_group_bytes is not None:
            put("scoring_group_bytes", int_field("SparseConfig", "scoring_group_bytes", self.scoring_group_bytes, 0))

    def _key(self) -> tuple:
        """The settings as a tuple of plain values (a tensor by shape and values)."""
        return tuple(setting_value(getattr(self, f.name)) for f in fields(self))

    def __eq__(self, other) -> bool:
        if other.__class__ is not self.__class__:
            return NotImplemented
        return self._key() == other._key()

    def __hash__(self) -> int:
        return hash(self._key())

    def scoring_groups(self, backend: str) -> tuple[int, int | None]:
        """``(group_bytes, layer_bytes)`` of the full steps' scoring on
        ``backend`` (a resolved backend name; see :func:`scoring_groups`
        and ``scoring_group_bytes``)."""
        return scoring_groups(self.scoring_group_bytes, backend)

    @property
    def kept_per_frame(self) -> int:
        """Kc + Ks."""
        return self.core + self.anchors

    @classmethod
    def for_preset(cls, name: str, **overrides) -> "SparseConfig":
        """The paper's settings for a preset name (``overrides`` replace fields)."""
        if name not in PAPER_SETTINGS:
            raise ValueError(f"unknown preset {name!r} for SparseConfig.for_preset; expected one of "
                             f"{list(PAPER_SETTINGS)}")
        return cls(**{**PAPER_SETTINGS[name], **overrides})

    def replace(self, **changes) -> "SparseConfig":
        """A validated copy with ``changes`` applied."""
        return replace(self, **changes)

    def validate(self, layout: TokenLayout, num_layers: int, num_steps: int) -> None:
        """Checks the settings against a model before any compute.

        Raises ``ValueError`` naming the argument with expected and actual values.
        """
        ns, f, h = layout.tokens_per_frame, layout.future_frames, layout.action_horizon
        if self.core > ns - self.anchors:
            raise ValueError(f"SparseConfig: core + anchors = {self.core} + {self.anchors} = "
                             f"{self.kept_per_frame} exceeds tokens per frame Ns = {ns}")
        if h % f:
            raise ValueError(f"action horizon H = {h} (action tokens) must be divisible by the number of "
                             f"future frames F = {f}: each frame is scored by its own group of H/F queries")
        late = [s for s in self.full_steps if s >= num_steps]
        if late:
            raise ValueError(f"SparseConfig.full_steps {self.full_steps} has steps {late} beyond the "
                             f"{num_steps} denoising steps (valid: 0..{num_steps - 1})")
        self.query_weight_matrix(f, h // f)

    def query_weight_matrix(self, frames: int, group: int, device=None) -> torch.Tensor:
        """alpha (F, G) float32, rows normalised to sum 1."""
        if isinstance(self.query_weights, str):
            w = ops.query_weights(group, self.query_weights).expand(frames, group)
        else:
            w = self.query_weights  # checked in __post_init__: CPU float32, rows of positive sum
            if w.dim() == 1:
                w = w.expand(frames, -1)
            if tuple(w.shape) != (frames, group):
                raise ValueError(f"SparseConfig.query_weights must have shape (G,) = ({group},) or (F, G) = "
                                 f"({frames}, {group}), got {tuple(self.query_weights.shape)}")
            w = w / w.sum(dim=1, keepdim=True)
        return w.contiguous().to(device)
