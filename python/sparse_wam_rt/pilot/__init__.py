"""Pilot: the Sparse-WAM engine.

scoring (``profiling``: LSE capture and per-layer scores) -> selection
(``config``: SparseConfig; ``ops.select_tokens``) -> packing (``packing``:
the PackPlan of one selection) -> execution (``attention``: block-visibility
attention; ``schedule``: sigmas and Euler; ``engine``: the chunk loop) ->
``policy``: :func:`enable`. ``measures``: overlaps and score maps.
"""

from .config import PAPER_SETTINGS, SparseConfig
from .engine import MODES, ChunkResult, PilotEngine, SparseStep, StepRecord
from .packing import PackPlan
from .policy import PolicyOutput, SparseWAMPolicy, enable
from .schedule import SamplerConfig, flow_matching_sigmas

__all__ = ["SparseConfig", "PAPER_SETTINGS", "SamplerConfig", "flow_matching_sigmas", "PilotEngine",
           "SparseStep", "ChunkResult", "StepRecord", "MODES", "PackPlan", "enable", "SparseWAMPolicy",
           "PolicyOutput"]
