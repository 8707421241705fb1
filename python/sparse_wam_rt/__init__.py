"""sparse_wam_rt: Sparse-WAM and its Pilot engine for world action models.

Pilot scores, at the first denoising step of each action chunk, how strongly
the action tokens attend to every future-frame token (from the attention's own
log-sum-exp), keeps per-frame core tokens plus shared spatial anchors, and runs
the remaining steps on a compact fixed-length sequence.

Public surface:
    ops (also at top level): action_future_scores, layer_quality,
        select_tokens, query_weights, pack_tokens, scatter_merge,
        scatter_merge_ (the merge in place)
        cuda_kernels_built (whether this build has them)
    reference: the pure-PyTorch spec of every op
    enable(model, config, *, adapter, sampler) -> SparseWAMPolicy: the
        one-line switch; SparseWAMPolicy.sample / sample_dense -> PolicyOutput
    SparseConfig: budgets, informative layers, CV penalty, schedule, backend
    SamplerConfig: denoising steps, sigma shift, guidance scale
    WAMAdapter, TokenLayout, Segment: how a WAM describes itself to the engine
    models: reference WAMs and presets; adapters: the reference models' adapters
"""

import torch  # noqa: F401  (must be imported before the compiled extension)

from . import reference
from . import ops
from . import adapters, models, pilot
from .adapters import Segment, TokenLayout, WAMAdapter
from .pilot import PolicyOutput, SamplerConfig, SparseConfig, SparseWAMPolicy, enable
from .ops import (
    action_future_scores,
    cuda_kernels_built,
    layer_quality,
    pack_tokens,
    query_weights,
    scatter_merge,
    scatter_merge_,
    select_tokens,
)

__version__ = "0.1.0"

__all__ = [
    "ops",
    "reference",
    *ops.__all__,  # the ops, also at top level
    "cuda_kernels_built",
    "enable",
    "SparseConfig",
    "SamplerConfig",
    "SparseWAMPolicy",
    "PolicyOutput",
    "WAMAdapter",
    "TokenLayout",
    "Segment",
    "adapters",
    "models",
    "pilot",
]
