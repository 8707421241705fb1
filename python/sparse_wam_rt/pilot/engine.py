"""The Pilot chunk loop (ALGORITHM.md section 4).

One action chunk, T flow-matching steps:

    prepare    : the chunk's context (adapter.prepare; with CUDA graphs and a
                 capturable prepare, a recorded graph whose outputs the
                 steps read in place)                        [ContextStep]
    full step  : dense forward of every branch; the conditional branch is
                 profiled in every layer -> scores (B, L, F, Ns)
                 -> select_tokens, in the step              [ProfiledStep]
                 -> cache the future velocity
    sparse step: the selection's index maps (PackPlan), pack the future
                 latents and the context's per-token tables with them,
                 forward the packed sequence,
                 merge into the cache in place: kept rows from this step,
                 the others stay the full step's
    every step : Euler update of all future latents and of the actions

Selections and caches live for one chunk. Every step is a function of
tensors with static shapes, no ``.item()`` and no data-dependent Python
branches (:class:`ProfiledStep` for full steps, :class:`SparseStep` for the
packed ones, :class:`DenseStep` for the baseline): the :class:`StepRunner`
of the chosen backend (``SparseConfig.backend``) runs it eagerly, compiled,
or replayed as a CUDA graph. All the graphs of one engine share one memory
pool (they never run concurrently), so a Sparse-WAM chunk holds one pool the
size of its largest step, as the dense baseline does.
"""

from __future__ import annotations

import copy
import dataclasses
import warnings
import weakref
from dataclasses import dataclass, field
from typing import Any, Callable

import torch

from .. import ops
from ..adapters.base import TokenContext, WAMAdapter
from ..fields import int_arg
from .attention import LayoutAttention
from .config import SparseConfig, setting_value
from .graphs import (CaptureDeviceError, StaticBuffers, StaticStep, TensorTree, WeightAddresses, compile_step,
                     resolve_backend)
from .packing import PackPlan, check_context
from .profiling import ScoreProfiler, probe_flash_native_gqa
from .schedule import SamplerConfig, StepSchedule, euler_update, flow_matching_sigmas

__all__ = ["PilotEngine", "StepFunction", "DenseStep", "ProfiledStep", "SparseStep", "ContextStep", "StepRunner",
           "ChunkResult", "StepRecord", "MODES"]

#: ``sparse``: Pilot. ``dense``: every step dense, nothing profiled (the
#: baseline). ``profile``: every step dense *and* profiled (diagnostics:
#: cross-step overlap), off the timed path.
MODES = ("sparse", "dense", "profile")


@dataclass
class StepRecord:
    """What one step did (kept only with ``trace=True``).

    Attributes:
        step: k. kind: ``"full"`` or ``"sparse"``. sigma: sigma_k.
        v_future: (B, F*Ns, C) float32 velocity the sampler used (merged on sparse steps).
        v_action: (B, H, A) float32.
        v_future_packed: (B, F*K, C) on sparse steps, else ``None``: the
            step's packed velocity, i.e. the rows of v_future at the kept
            positions (``PackPlan.future_index`` order).
        cached: (B, F*Ns, C) the cache the merge read (sparse steps), else ``None``.
    """

    step: int
    kind: str
    sigma: float
    v_future: torch.Tensor
    v_action: torch.Tensor
    v_future_packed: torch.Tensor | None = None
    cached: torch.Tensor | None = None


@dataclass
class ChunkResult:
    """One action chunk.

    Attributes:
        actions: (B, H, A) float32 denoised action chunk.
        future: (B, F*Ns, C) float32 predicted future latents (tokens).
        selection: (B, F, Kc+Ks) int64 of the last full step (sparse mode).
        scores: (B, L, F, Ns) float32 of the last profiled step; in sparse
            mode only if ``SparseConfig.keep_scores`` says so (by default,
            not when CUDA graphs record the steps), else ``None``.
        step_scores: per step, the scores of that step (profile mode).
        full_steps: steps that ran dense.
        records: per-step :class:`StepRecord` (``trace=True``).
        captures: per profiled step, per layer, the captured ``q_act``,
            ``k_fut``, ``lse`` (``capture=True``).
    """

    actions: torch.Tensor
    future: torch.Tensor
    selection: torch.Tensor | None = None
    scores: torch.Tensor | None = None
    step_scores: list = field(default_factory=list)
    full_steps: tuple[int, ...] = ()
    records: list = field(default_factory=list)
    captures: list = field(default_factory=list)


def _rows(x: torch.Tensor, branches: int) -> torch.Tensor:
    """Branch rows: the sample rows repeated (conditional first)."""
    return x if branches == 1 else x.repeat(branches, *([1] * (x.dim() - 1)))


def _guide(v: torch.Tensor, branches: int, scale: float) -> torch.Tensor:
    """Classifier-free guidance on float32 velocities: ``v_u + w (v_c - v_u)``."""
    v = v.float()
    if branches == 1:
        return v
    cond, uncond = v.chunk(2)
    return uncond + scale * (cond - uncond)


class StepFunction:
    """One denoising step of every branch, as a function of tensors.

    Subclasses define ``inputs(...)`` (the flat tensor list) and
    ``fn(*inputs)``; every tensor ``fn`` reads is an argument, which is what
    CUDA-graph capture and ``torch.compile`` need. The non-tensor structure
    (adapter, attention plan, context layout, guidance) is fixed per policy,
    so one step's :meth:`executor_fn` can run later chunks' inputs too (see
    :class:`StepRunner`).
    """

    #: Attributes that hold this step's chunk tensors; :meth:`fn` reads none
    #: of them (it reads its arguments), so :meth:`executor_fn` drops them.
    chunk_tensors = ("context", "_context_tensors")

    def __init__(self, adapter: WAMAdapter, context: TokenContext, attention: LayoutAttention,
                 sampler: SamplerConfig):
        self.adapter = adapter
        self.context = context
        self.attention = attention
        self.branches = sampler.branches
        self.guidance_scale = float(sampler.guidance_scale)
        tree = TensorTree(context, what="context", opaque_leaves=True)
        self._context_tensors = tree.tensors
        # The context's structure without its tensors: what fn rebuilds a context from.
        self._context_tree = tree.shell()
        self._batch = context.batch

    def context_tensors(self) -> list[torch.Tensor]:
        """The context's tensors, in the order :meth:`fn` takes them."""
        return list(self._context_tensors)

    def structure(self) -> tuple:
        """Settings, beyond the inputs' shapes, that change what :meth:`fn`
        computes or returns (here: the forward's rows B'): steps that differ
        here need executors of their own."""
        return (self._batch,)

    def context_shell(self) -> TensorTree | None:
        """The context without its tensors: the non-tensor values (layout,
        constants in ``extras``) that :meth:`executor_fn` keeps, and that a
        compiled or recorded executor bakes in."""
        return self._context_tree

    def executor_fn(self):
        """:meth:`fn` of a copy of this step that holds none of its chunk's tensors.

        A runner keeps its executor for the policy's life. Keeping this step's
        own ``fn`` would keep its chunk's context (and packed context) alive
        next to every later chunk's: at FastWAM, text K/V of 360 MiB.
        """
        shell = copy.copy(self)
        for name in self.chunk_tensors:
            setattr(shell, name, None)
        return shell.fn

    def _context(self, tensors) -> TokenContext:
        return self._context_tree.rebuild(tensors)

    def _velocities(self, ctx, x_future, x_action, sigma, attention=None):
        """Guided float32 velocities of the forward over every branch."""
        x_future, x_action = _rows(x_future, self.branches), _rows(x_action, self.branches)
        out = self.adapter.forward(ctx, x_future, x_action, sigma.expand(ctx.batch),
                                   self.attention if attention is None else attention)
        name = type(self.adapter).__name__
        if not (isinstance(out, (tuple, list)) and len(out) == 2 and all(isinstance(v, torch.Tensor) for v in out)):
            got = f"a {type(out).__name__} of {len(out)}" if isinstance(out, (tuple, list)) else type(out).__name__
            raise TypeError(f"{name}.forward must return a pair of tensors (v_future, v_action), got {got}")
        v_future, v_action = out
        for what, v in (("v_future", v_future), ("v_action", v_action)):
            if not v.is_floating_point():  # cast to float32 below, it would run and mean nothing
                raise TypeError(f"{name}.forward returned {what} of dtype {ops.dtype_name(v.dtype)}; "
                                "velocities must be floating point")
        if v_future.shape != x_future.shape or v_action.shape != x_action.shape:
            raise ValueError(f"{name}.forward returned velocities of shapes "
                             f"{tuple(v_future.shape)} and {tuple(v_action.shape)}, expected "
                             f"{tuple(x_future.shape)} and {tuple(x_action.shape)}")
        return (_guide(v_future, self.branches, self.guidance_scale),
                _guide(v_action, self.branches, self.guidance_scale))


class DenseStep(StepFunction):
    """A dense step (the baseline): ``fn(x_future, x_action, sigma, *context)``
    returns ``(v_future (B, F*Ns, C), v_action (B, H, A))`` float32."""

    #: Leading inputs that change from step to step; the rest change per chunk.
    per_step_inputs = 3

    def inputs(self, x_future, x_action, sigma) -> list[torch.Tensor]:
        """The flat tensor inputs of :meth:`fn`."""
        return [x_future, x_action, sigma, *self.context_tensors()]

    def fn(self, x_future, x_action, sigma, *context_tensors):
        """The step; every tensor it reads is an argument."""
        return self._velocities(self._context(context_tensors), x_future, x_action, sigma)

    def __call__(self, x_future, x_action, sigma):
        return self.fn(*self.inputs(x_future, x_action, sigma))


class ProfiledStep(StepFunction):
    """A Pilot full step: the dense forward of every branch, with the
    conditional branch scored in every layer (ALGORITHM.md section 1), and
    optionally the selection made from those scores.

    ``fn(x_future, x_action, sigma, alpha, *context)`` with alpha the (F, G)
    float32 query weights returns ``(v_future (B, F*Ns, C), v_action (B, H,
    A))`` float32, then the int64 selection (B, F, Kc+Ks) if ``select`` is
    given, then the float32 scores (B, L, F, Ns) if ``keep_scores``. These
    are outputs like the velocities (a CUDA graph or a compiled step returns
    them too); scores that are not kept are scratch of the step (in a graph,
    of its memory pool), not a buffer kept beside the cache. The profiler and
    its attention are built here, once: ``fn`` only resets the profiler, so
    a traced ``fn`` builds no plan and no object.

    Args:
        select: scores -> selection (``PilotEngine.select``), traceable, or
            ``None`` (profile mode: every step scored, none selects).
        keep_scores: return the scores (at least one of select and
            keep_scores must be on).
        scoring_groups: ``(group_bytes, layer_bytes)``, the layers scored per
            launch by their future keys' bytes (:class:`ScoreProfiler`;
            ``SparseConfig.scoring_groups``).
    """

    #: Leading inputs that change from step to step; alpha and the context change per chunk at most.
    per_step_inputs = 3

    def __init__(self, adapter: WAMAdapter, context: TokenContext, attention: LayoutAttention,
                 sampler: SamplerConfig, num_layers: int, cond_rows: int, *,
                 select: Callable[[torch.Tensor], torch.Tensor] | None = None, keep_scores: bool = True,
                 scoring_groups: tuple[int, int | None] = (0, None)):
        super().__init__(adapter, context, attention, sampler)
        if select is None and not keep_scores:
            raise ValueError("ProfiledStep: with neither select nor keep_scores the scores go nowhere")
        self.num_layers = num_layers
        self.cond_rows = cond_rows
        self.select = select
        self.keep_scores = bool(keep_scores)
        group_bytes, layer_bytes = scoring_groups
        self.profiler = ScoreProfiler(None, num_layers, cond_rows, group_bytes=group_bytes,
                                      group_layer_bytes=layer_bytes)
        self.profiled_attention = attention.with_profiler(self.profiler)

    def structure(self) -> tuple:
        """The forward's rows and what the outputs are: selection, scores."""
        return super().structure() + (self.select is not None, self.keep_scores)

    def inputs(self, x_future, x_action, sigma, alpha) -> list[torch.Tensor]:
        """The flat tensor inputs of :meth:`fn`."""
        return [x_future, x_action, sigma, alpha, *self.context_tensors()]

    def fn(self, x_future, x_action, sigma, alpha, *context_tensors):
        """The step (see class docstring); every tensor it reads is an argument."""
        self.profiler.reset(alpha)
        v_future, v_action = self._velocities(self._context(context_tensors), x_future, x_action, sigma,
                                              self.profiled_attention)
        scores = self.profiler.scores()
        outputs = (v_future, v_action)
        if self.select is not None:
            outputs += (self.select(scores),)
        return outputs + (scores,) if self.keep_scores else outputs


class SparseStep(StepFunction):
    """One packed denoising step, built once per selection.

    ``step(x_future, x_action, sigma, cached)`` with x_future (B, F*Ns, C)
    float32, x_action (B, H, A) float32, sigma a 0-dim float32 tensor and
    cached (B, F*Ns, C) float32 returns ``(v_future (B, F*Ns, C), v_action
    (B, H, A))`` float32: the packed forward of every branch, guidance, and
    the merge with the cache. The merge is written into ``cached`` in place
    (``ops.scatter_merge_``) and v_future *is* ``cached``: its omitted rows
    keep the full step's velocity, and its kept rows, which no step reads
    from the cache, become this step's. So a recorded sparse graph keeps no
    velocity buffer of its own (0.66 MiB at cosmos3-edge), and the merge
    moves the kept rows only.

    ``fn(*inputs(...))`` is the same computation with every tensor it reads
    passed explicitly: the sample inputs, the selection (B, F, K) int64 and
    the full context's tensors, with the same outputs. The function makes the
    selection's index maps itself (a :class:`PackPlan` of its own, at every
    call) and packs the context with them (:meth:`PackPlan.pack_context`). With CUDA
    graphs the selection is the full step's graph output, read in place, and
    the maps and the packed tables are scratch of the graph's pool: the
    chunk keeps no index tensors and no packed copy of the context beside the
    full one (at cosmos3-edge 0.09 MiB of maps and 0.93 MiB of rotary table).
    The packed velocity is not an output: it is the merged velocity's kept
    rows, and as an output a recorded graph would keep a buffer for it
    (0.36 MiB at cosmos3-edge).

    Attributes:
        plan: the :class:`PackPlan` of the selection, for callers that want
            its maps (diagnostics); the step itself does not use its tensors.
    """

    #: Leading inputs refreshed at every step: x_future, x_action, sigma,
    #: cached, and the selection, which a refresh step rewrites in place (the
    #: full step's output buffer with CUDA graphs, where it is read in place
    #: and costs no copy); the context changes once per chunk.
    per_step_inputs = 5
    chunk_tensors = StepFunction.chunk_tensors + ("plan",)

    def __init__(self, adapter: WAMAdapter, plan: PackPlan, context: TokenContext,
                 attention: LayoutAttention, sampler: SamplerConfig):
        super().__init__(adapter, context, attention, sampler)
        plan.check_rows(context.batch, "SparseStep: context")
        self.plan = plan
        # fn reads the layout, not self.plan: the executor's copy (executor_fn)
        # holds no plan, since a plan keeps the chunk's selection.
        self._layout = plan.layout

    def inputs(self, x_future, x_action, sigma, cached) -> list[torch.Tensor]:
        """The flat tensor inputs of :meth:`fn`."""
        return [x_future, x_action, sigma, cached, self.plan.selection, *self.context_tensors()]

    def fn(self, x_future, x_action, sigma, cached, selection, *context_tensors):
        """The step (see class docstring); every tensor it reads is an argument."""
        plan = PackPlan(self._layout, selection, self.branches)
        ctx = plan.pack_context(self._context(context_tensors))
        x_packed = ops.pack_tokens(x_future, plan.future_index, check_index=False)
        v_packed, v_action = self._velocities(ctx, x_packed, x_action, sigma)
        return ops.scatter_merge_(v_packed, cached, plan.future_index, check_index=False), v_action

    def __call__(self, x_future, x_action, sigma, cached):
        return self.fn(*self.inputs(x_future, x_action, sigma, cached))


class ContextStep:
    """A chunk's preparation, ``adapter.prepare(conditions)``, as a function of tensors.

    ``fn(*condition_tensors)`` returns the context's tensors as a tuple
    (:class:`~.graphs.TensorTree` order), and :meth:`context` rebuilds the
    :class:`TokenContext` from them. For an adapter whose ``prepare`` is
    capturable (:attr:`WAMAdapter.capturable_prepare`) the engine runs it
    through a graphs runner: recorded once per condition shape, replayed per
    chunk. Its outputs are then the context every step's graph reads in place
    (:meth:`~.graphs.StaticBuffers.share_outputs`), so no chunk builds an
    eager context beside the static one; at fastwam-joint that is 360 MiB of
    text K/V not held twice, through the whole chunk.

    One object per engine, holding no chunk tensors: :meth:`inputs` notes the
    structure of the chunk's conditions (part of :meth:`structure`, so a new
    structure gets an executor of its own), and ``fn`` the structure of the
    context it returns, per condition structure and shapes.
    """

    #: No input changes within a chunk: each is copied in once a chunk, into a
    #: buffer of its own (not one shared with the steps' per-step inputs, which
    #: a pass-through output of prepare() would then alias).
    per_step_inputs = 0

    def __init__(self, adapter: WAMAdapter, unconditional: bool):
        self.adapter = adapter
        self.unconditional = bool(unconditional)
        self._conditions: TensorTree | None = None
        self._key = None
        self._contexts: dict = {}  # (conditions' structure, shapes, dtypes) -> the context's TensorTree

    def structure(self) -> tuple:
        """The unconditional flag and the conditions' structure (set by :meth:`inputs`)."""
        return (self.unconditional, None if self._conditions is None else self._conditions.structure)

    def inputs(self, conditions: Any) -> list[torch.Tensor]:
        """The conditions' tensors, on the model's device (moved there if they are not)."""
        tree = TensorTree(conditions, what="conditions")
        if not tree.tensors:
            raise ValueError(f"conditions ({type(conditions).__name__}) hold no tensor: "
                             "there is nothing to record prepare() on")
        device = self.adapter.device
        tensors = [t if t.device == device else t.to(device) for t in tree.tensors]
        self._conditions = tree.shell()
        self._key = (tree.structure, tuple((tuple(t.shape), t.dtype) for t in tensors))
        return tensors

    def fn(self, *condition_tensors):
        """``adapter.prepare`` of the conditions rebuilt from their tensors; the context's tensors."""
        ctx = self.adapter.prepare(self._conditions.rebuild(condition_tensors), unconditional=self.unconditional)
        tree = TensorTree(ctx, what=f"{type(self.adapter).__name__}.prepare()")
        known = self._contexts.setdefault(self._key, tree.shell())
        if known.structure != tree.structure:
            raise ValueError(f"{type(self.adapter).__name__}.prepare() returned a context of another structure "
                             "than before for conditions of the same structure and shapes: a recorded "
                             "prepare() needs one structure per condition shape")
        return tuple(tree.tensors)

    def context_shell(self) -> None:
        """None: the conditions' structure is part of :meth:`structure`, so a
        new one gets an executor of its own."""
        return None

    def executor_fn(self):
        """:meth:`fn` (this object holds no chunk tensors)."""
        return self.fn

    def context(self, tensors) -> TokenContext:
        """The :class:`TokenContext` of ``fn``'s outputs for the last :meth:`inputs`."""
        return self._contexts[self._key].rebuild(tensors)


class StepRunner:
    """Runs steps with an execution backend, recording each step shape once.

    The first step object of a given shape (step kind, batch rows and the
    shapes/dtypes of its tensors) becomes that shape's *executor*: its
    :meth:`~StepFunction.executor_fn` (its ``fn`` without its chunk's
    tensors) is compiled (``compile``) and/or recorded as a CUDA graph
    (``graphs``) once, and later steps of that shape, in this chunk or the
    next, only supply their tensors. That is valid because a step's
    non-tensor structure (adapter, attention plan, context layout, guidance)
    is fixed per policy and shape. The context's non-tensor values (its
    :meth:`~StepFunction.context_shell`: e.g. a float in ``extras``) are
    checked against the executor's at each new step object: where one
    changed, an eager runner makes a new executor for it, and a compiled or
    recorded one, which has the old value baked in, raises ``ValueError``
    naming it (pass values that change per chunk as tensors).

    Args:
        backend: a concrete backend from :func:`~sparse_wam_rt.pilot.graphs.resolve_backend`.
        pool: a callable returning the CUDA graph memory pool to record into
            (shared by the runners of one engine), or ``None`` for a private
            pool per graph.
        buffers: the :class:`~sparse_wam_rt.pilot.graphs.StaticBuffers` bank
            of the recorded steps (shared by the runners of one engine: the
            full and the sparse step then read the chunk's context from the
            same buffers, each filled once per chunk).
        fallback: if compiling a step fails (at its first call), warn and
            run that step with the same backend without ``torch.compile``
            (what ``backend="auto"`` asks for); otherwise the error propagates.
    """

    def __init__(self, backend: str, pool=None, buffers: StaticBuffers | None = None, fallback: bool = False):
        self.backend = backend
        self._pool = pool
        self.buffers = StaticBuffers() if buffers is None else buffers
        self.fallback = fallback
        self.fell_back: dict[str, str] = {}  # step class name -> why it runs uncompiled
        self._executors: dict[tuple, Any] = {}
        # signature -> (the executor's context shell, the last step object found to match it)
        self._made_with: dict[tuple, tuple[TensorTree | None, weakref.ref]] = {}

    def _signature(self, step: StepFunction, inputs: list[torch.Tensor]) -> tuple:
        # An input that is another recorded step's output is read in place, so
        # the executor is recorded against that very tensor: another upstream
        # recording (say, a context recorded again for conditions of another
        # dtype) gets executors of its own.
        return (type(step), step.structure(),
                tuple((tuple(t.shape), t.dtype, t.device, id(t) if self.buffers.is_output(t) else None)
                      for t in inputs))

    def has_executor(self, step, inputs: list[torch.Tensor]) -> bool:
        """Whether a call with this step and these inputs replays an executor
        recorded before (rather than recording one)."""
        return self._signature(step, inputs) in self._executors

    @property
    def recorded(self) -> int:
        """How many step shapes have been compiled/recorded so far."""
        return len(self._executors)

    @property
    def reuses_outputs(self) -> bool:
        """Whether a step's outputs may be static buffers that its next call
        overwrites (CUDA graphs); eager and compiled steps return new tensors."""
        return "graphs" in self.backend

    def _executor(self, step: StepFunction, inputs: list[torch.Tensor], compiled: bool):
        if compiled:
            # Traced code cannot try the flash op's GQA form: settle it eagerly first.
            probe_flash_native_gqa(inputs[0].device)
        run = compile_step(step.executor_fn()) if compiled else step.executor_fn()
        if "graphs" in self.backend:  # the warm-up calls inside compile a compiled fn
            capture = inputs[0].is_cuda
            pool = self._pool() if capture and self._pool is not None else None
            run = StaticStep(run, inputs, capture=capture, pool=pool, buffers=self.buffers,
                             per_call_inputs=step.per_step_inputs)
        return run

    def _reusable(self, key: tuple, step) -> bool:
        """Whether the executor of ``key`` computes what ``step`` would: its
        context's non-tensor values are the same (checked once per step object)."""
        recorded, checked = self._made_with[key]
        if checked() is step:
            return True
        changed = recorded.difference(step.context_shell(), "context") if recorded is not None else None
        if changed and self.backend != "eager":
            raise ValueError(
                f"{type(step).__name__}: the chunk's context differs from the one its {self.backend} "
                f"executor was made with, in a value that is not a tensor ({changed}). A compiled or "
                "recorded step has such values baked in: pass values that change from chunk to chunk as "
                "tensors, or use backend='eager'")
        if not changed:
            self._made_with[key] = recorded, weakref.ref(step)
        return not changed

    def __call__(self, step: StepFunction, inputs: list[torch.Tensor]):
        key = self._signature(step, inputs)
        run = self._executors.get(key)
        if run is not None and self._reusable(key, step):
            return run(*inputs)
        compiled = "compile" in self.backend
        try:
            run = self._executor(step, inputs, compiled)
            out = run(*inputs)  # a compiled step without graphs compiles here
        except Exception as err:
            if not (compiled and self.fallback) or isinstance(err, CaptureDeviceError):
                raise
            name = type(step).__name__
            self.fell_back[name] = f"{type(err).__name__}: {str(err).splitlines()[0] if str(err) else ''}"
            warnings.warn(f"torch.compile failed for the {name} ({self.fell_back[name]}); running it with "
                          f"{self.backend.replace('compile+', '').replace('compile', 'eager')} instead",
                          RuntimeWarning, stacklevel=3)
            run = self._executor(step, inputs, compiled=False)
            out = run(*inputs)
        self._executors[key] = run
        self._made_with[key] = step.context_shell(), weakref.ref(step)
        return out


class PilotEngine:
    """Runs action chunks of one WAM, dense or with Pilot.

    Args:
        adapter: the WAM's :class:`~sparse_wam_rt.adapters.WAMAdapter`.
        config: the :class:`SparseConfig` (budgets, layers, schedule).
        sampler: the :class:`SamplerConfig` (steps, shift, guidance).

    Every setting is checked against the adapter's layout here, before any
    compute. The settings are fixed from then on (the schedule, the packed
    layout and the recorded steps are built from them): assigning ``config``
    may change its ``backend`` and ``keep_scores`` only, and ``sampler`` not
    at all; anything else needs a new engine (``enable`` again).
    """

    #: SparseConfig fields that may change after the engine is built: how steps run and what a chunk
    #: keeps, not what they compute (keep_scores is part of the full step's recorded structure).
    MUTABLE_CONFIG_FIELDS = ("backend", "keep_scores")

    def __init__(self, adapter: WAMAdapter, config: SparseConfig, sampler: SamplerConfig):
        if not isinstance(config, SparseConfig):
            raise TypeError(f"config must be a SparseConfig, got {type(config).__name__}")
        if not isinstance(sampler, SamplerConfig):
            raise TypeError(f"sampler must be a SamplerConfig, got {type(sampler).__name__}")
        if sampler.branches == 2 and not adapter.supports_guidance:
            raise ValueError(f"SamplerConfig.guidance_scale = {sampler.guidance_scale}, but "
                             f"{type(adapter).__name__} has no condition to drop for the unconditional "
                             "branch: use guidance_scale=1.0")
        self.adapter = adapter
        self._config = config
        self._sampler = sampler
        self.layout = adapter.layout()
        self.spec = adapter.attention_spec()
        config.validate(self.layout, self.spec.num_layers, sampler.num_steps)
        self.channels, self.action_dim = adapter.latent_shapes()
        self.schedule = StepSchedule(sampler.num_steps, config.full_steps)
        self.packed_layout = self.layout.with_tokens_per_frame(config.kept_per_frame)
        scale = self.spec.softmax_scale
        self.dense_attention = LayoutAttention(self.layout, scale, spec=self.spec)
        self.packed_attention = LayoutAttention(self.packed_layout, scale, spec=self.spec)
        f = self.layout.future_frames
        self._alpha_cpu = config.query_weight_matrix(f, self.layout.action_horizon // f)
        self._alpha: dict[torch.device, torch.Tensor] = {}
        self._sigmas: dict[torch.device, torch.Tensor] = {}
        self._weights: WeightAddresses | None = None  # made at the first graphs chunk (it hooks nn.Module)
        self.reset()

    def reset(self) -> None:
        """Forgets every recorded step (CUDA graphs, compiled executors) and
        the static buffers they read: the next chunk records them again. The
        engine does it itself when the model's weights moved (see
        :class:`~sparse_wam_rt.pilot.graphs.WeightAddresses`); call it to free
        their memory, e.g. before moving the model off the GPU."""
        # One runner per step kind, kept across chunks: a CUDA graph or a
        # compiled step is recorded once per policy and shape, then replayed.
        # Built for the model's device at the first chunk (a model may move
        # to the GPU after enable()).
        self.runners: dict[str, StepRunner] = {}
        self._recorded_on = None  # the model's device when the runners were made
        self._graph_pool = None
        self.static_buffers = StaticBuffers()
        self._context_step = ContextStep(self.adapter, unconditional=self._sampler.branches == 2)

    @property
    def config(self) -> SparseConfig:
        """The :class:`SparseConfig`; assigning a new one may change ``backend`` and ``keep_scores`` only."""
        return self._config

    @config.setter
    def config(self, new: SparseConfig) -> None:
        if not isinstance(new, SparseConfig):
            raise TypeError(f"config must be a SparseConfig, got {type(new).__name__}")
        for f in dataclasses.fields(SparseConfig):
            a, b = getattr(self._config, f.name), getattr(new, f.name)
            if f.name not in self.MUTABLE_CONFIG_FIELDS and setting_value(a) != setting_value(b):
                raise ValueError(f"SparseConfig.{f.name} cannot change after enable() ({a!r} -> {b!r}): the "
                                 "engine's schedule, layouts and recorded steps are built from it; call enable() "
                                 f"again with the new config (only {', '.join(self.MUTABLE_CONFIG_FIELDS)} may change)")
        self._config = new

    @property
    def sampler(self) -> SamplerConfig:
        """The :class:`SamplerConfig` (fixed: call ``enable`` again for another)."""
        return self._sampler

    @sampler.setter
    def sampler(self, new) -> None:
        raise AttributeError("the sampler cannot change after enable(): the steps' noise levels and guidance are "
                             "built from it; call enable() again with the new SamplerConfig")

    @property
    def backend(self) -> str:
        """The concrete execution backend for the model's current device."""
        return resolve_backend(self.config.backend, self.adapter.device)

    def _runner(self, kind: str, backend: str | None = None) -> StepRunner:
        backend = self.backend if backend is None else backend
        if kind not in self.runners or self.runners[kind].backend != backend:
            self.runners[kind] = StepRunner(backend, pool=self.graph_pool, buffers=self.static_buffers,
                                            fallback=self.config.backend == "auto")
        return self.runners[kind]

    def graph_pool(self):
        """The CUDA graph memory pool every graph of this engine records into (made on first use)."""
        if self._graph_pool is None:
            self._graph_pool = torch.cuda.graph_pool_handle()
        return self._graph_pool

    # -- helpers -------------------------------------------------------------

    def alpha(self, device) -> torch.Tensor:
        """Query weights (F, G) float32 on ``device``."""
        device = torch.device(device)
        if device not in self._alpha:
            self._alpha[device] = self._alpha_cpu.to(device)
        return self._alpha[device]

    def sigmas(self, device) -> torch.Tensor:
        """sigma_0..sigma_T float32 (T+1,) on ``device`` (built once per device)."""
        device = torch.device(device)
        if device not in self._sigmas:
            self._sigmas[device] = flow_matching_sigmas(self.sampler.num_steps, self.sampler.shift, device=device)
        return self._sigmas[device]

    def initial_noise(self, batch: int, generator: torch.Generator | None = None):
        """``(x_future (B, F*Ns, C), x_action (B, H, A))`` float32 standard normal.

        Drawn on the CPU generator, then moved: a seed gives the same noise on
        every device. ``batch``: B >= 1; ``generator``: a CPU
        ``torch.Generator`` or ``None`` (torch's global one).
        """
        batch = int_arg("initial_noise: batch", batch, 1)
        if generator is not None and not isinstance(generator, torch.Generator):
            raise TypeError(f"initial_noise: generator must be a torch.Generator, got {type(generator).__name__}")
        if generator is not None and generator.device.type != "cpu":
            raise ValueError("initial_noise: generator must be a CPU torch.Generator (the noise is drawn on the "
                             "CPU, so that a seed gives the same noise on every device), got one on "
                             f"{generator.device}")
        # dtype and device spelled out: torch's global defaults (set_default_dtype/device) must not change the noise.
        draw = dict(generator=generator, dtype=torch.float32, device="cpu")
        x_f = torch.randn(batch, self.layout.future.length, self.channels, **draw)
        x_a = torch.randn(batch, self.layout.action_horizon, self.action_dim, **draw)
        return x_f.to(self.adapter.device), x_a.to(self.adapter.device)

    def _check_noise(self, noise, batch):
        if not (isinstance(noise, (tuple, list)) and len(noise) == 2
                and all(isinstance(t, torch.Tensor) for t in noise)):
            raise TypeError("noise must be a pair of tensors (x_future (B, F*Ns, C), x_action (B, H, A)), "
                            f"got {type(noise).__name__}")
        x_f, x_a = noise
        want_f = (batch, self.layout.future.length, self.channels)
        want_a = (batch, self.layout.action_horizon, self.action_dim)
        if tuple(x_f.shape) != want_f:
            raise ValueError(f"noise[0] (future latents) must have shape (B, F*Ns, C) = {want_f}, got {tuple(x_f.shape)}")
        if tuple(x_a.shape) != want_a:
            raise ValueError(f"noise[1] (actions) must have shape (B, H, A) = {want_a}, got {tuple(x_a.shape)}")
        for i, t in enumerate(noise):  # integer noise would be cast to float and run, meaningless
            if not t.is_floating_point():
                raise TypeError(f"noise[{i}] must be a floating-point tensor, got {ops.dtype_name(t.dtype)}")
            if t.is_meta:
                raise ValueError(f"noise[{i}] is a meta tensor (shape only, no values): pass noise with values")
        device = self.adapter.device
        return x_f.to(device, torch.float32), x_a.to(device, torch.float32)

    def keeps_scores(self) -> bool:
        """Whether sparse chunks return their scores (``SparseConfig.keep_scores``;
        by default where that costs no memory: with no CUDA graphs)."""
        keep = self.config.keep_scores
        return "graphs" not in self.backend if keep is None else keep

    def prepare(self, conditions: Any) -> TokenContext:
        """The chunk's context over the full layout, batch B * branches.

        ``adapter.prepare``, eagerly; with a graphs backend and an adapter
        whose prepare is capturable, replayed from a CUDA graph instead
        (:class:`ContextStep`: the context is then the graph's outputs, read
        in place by the steps' graphs). Not compiled: it runs once a chunk.
        """
        step = self._context_step
        if not (self.adapter.capturable_prepare and "graphs" in self.backend):
            return self.adapter.prepare(conditions, unconditional=step.unconditional)
        # In the steps' shared pool: a pool of its own reserved 42 MiB more at
        # fastwam-joint (H200, run r against run q).
        runner = self._runner("context", "graphs")
        inputs = step.inputs(conditions)
        replay = runner.has_executor(step, inputs)
        try:
            return step.context(runner(step, inputs))
        except Exception as err:
            # a failed replay, or a device no graph can be recorded on: not prepare()'s doing
            if replay or isinstance(err, CaptureDeviceError):
                raise
            name = type(self.adapter).__name__
            raise RuntimeError(
                f"{name}.prepare() failed to be recorded as a CUDA graph ({type(err).__name__}: {err}). "
                f"{name}.capturable_prepare is True, which promises a prepare() with no host "
                "synchronisation and no host-to-device copy after its first call; set it to False "
                "to build the context eagerly every chunk") from err

    def select(self, scores: torch.Tensor) -> torch.Tensor:
        """Kept positions (B, F, Kc+Ks) from scores (B, L, F, Ns)."""
        c = self.config
        return ops.select_tokens(scores, core=c.core, anchors=c.anchors,
                                 informative_layers=c.informative_layers, cv_penalty=float(c.cv_penalty))

    def build_sparse_step(self, ctx: TokenContext, selection: torch.Tensor) -> SparseStep:
        """The sparse step of one selection, on the chunk's context (its plan
        makes the index maps only when asked; the step makes its own)."""
        plan = PackPlan(self.layout, selection, self.sampler.branches)
        return SparseStep(self.adapter, plan, ctx, self.packed_attention, self.sampler)

    def _drop_stale_recordings(self, device: torch.device, backend: str) -> None:
        """Resets the recorded steps that no longer fit the model: made for
        another device (they would only hold its memory), or, with CUDA
        graphs, for weights since replaced, moved or cast (the graphs read
        them where they were recorded)."""
        if self.runners and self._recorded_on != device:
            self.reset()
        self._recorded_on = device
        if "graphs" not in backend:
            return
        if self._weights is None:
            self._weights = WeightAddresses(self.adapter.model)
        if self._weights.moved() and self.runners:
            warnings.warn(f"{type(self.adapter.model).__name__}: parameters or buffers were replaced, moved "
                          "or cast since this policy recorded its CUDA graphs; recording them again (weights "
                          "copied in place, e.g. load_state_dict, keep the recorded graphs)",
                          RuntimeWarning, stacklevel=4)
            self.reset()

    # -- the chunk loop --------------------------------------------------------

    # A sampler: no step is differentiated (the model updates activations in
    # place). Inference mode, as the policy's calls use: the static buffers a
    # graphs runner makes are inference tensors, which a later call outside
    # inference mode could not refill.
    @torch.inference_mode()
    def run_chunk(self, conditions: Any, noise=None, *, mode: str = "sparse",
                  generator: torch.Generator | None = None, trace: bool = False,
                  capture: bool = False) -> ChunkResult:
        """Denoises one action chunk.

        Args:
            conditions: the adapter's condition object (batch B).
            noise: ``(x_future (B, F*Ns, C), x_action (B, H, A))`` initial
                noise; drawn from ``generator`` when ``None``.
            mode: one of :data:`MODES`.
            trace: keep a :class:`StepRecord` per step.
            capture: keep the profiled layers' q/k/LSE (tests).

        Returns:
            A :class:`ChunkResult`.
        """
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        device, backend = self.adapter.device, self.backend  # the backend resolved: fails before any compute
        if generator is not None and not isinstance(generator, torch.Generator):
            raise TypeError(f"generator must be a torch.Generator, got {type(generator).__name__}")
        batch = self.adapter.batch_size(conditions)
        if batch < 1:
            raise ValueError(f"conditions have batch {batch}: a chunk needs at least one sample")
        x_f, x_a = self._check_noise(noise if noise is not None else self.initial_noise(batch, generator), batch)
        branches = self.sampler.branches
        self._drop_stale_recordings(device, backend)
        self.static_buffers.new_epoch()  # a new chunk: its context is copied in once
        ctx = self.prepare(conditions)
        check_context(ctx, self.layout, f"{type(self.adapter).__name__}.prepare()")
        if ctx.batch != batch * branches:
            raise ValueError(f"{type(self.adapter).__name__}.prepare() returned batch {ctx.batch}, expected "
                             f"B * branches = {batch} * {branches}")
        sigmas = self.sigmas(x_f.device)
        result = ChunkResult(actions=x_a, future=x_f)
        # The dense baseline's step (its context is fixed for the chunk); Pilot's
        # full steps build their own, profiled one.
        dense_step = DenseStep(self.adapter, ctx, self.dense_attention, self.sampler) if mode == "dense" else None
        full_steps, step, cached, profiled, cached_record = [], None, None, None, None
        scores_are_a_buffer = selection_is_a_buffer = False
        keep_scores = mode == "profile" or self.keeps_scores()
        for k in range(self.sampler.num_steps):
            sigma, sigma_next = sigmas[k], sigmas[k + 1]
            full = mode != "sparse" or self.schedule.is_full(k)
            if full and mode == "dense":
                v_f, v_a = self._runner("dense")(dense_step, dense_step.inputs(x_f, x_a, sigma))
                full_steps.append(k)
            elif full and capture:
                # Diagnostics: an eager profiled forward that keeps every layer's q/k/LSE.
                profiler = ScoreProfiler(self.alpha(x_f.device), self.spec.num_layers, batch, capture=True)
                v_f, v_a = DenseStep(self.adapter, ctx, self.dense_attention.with_profiler(profiler),
                                     self.sampler)(x_f, x_a, sigma)
                result.captures.append(profiler.captured)
                result.scores = profiler.scores()
                if mode == "sparse":
                    result.selection = self.select(result.scores)
            elif full:
                if profiled is None:  # one per chunk: a refresh step reuses its context buffers
                    profiled = ProfiledStep(self.adapter, ctx, self.dense_attention, self.sampler,
                                            self.spec.num_layers, batch,
                                            select=self.select if mode == "sparse" else None,
                                            keep_scores=keep_scores,
                                            scoring_groups=self.config.scoring_groups(backend))
                runner = self._runner("full")
                v_f, v_a, *rest = runner(profiled, profiled.inputs(x_f, x_a, sigma, self.alpha(x_f.device)))
                # A replayed graph rewrites its outputs at every replay: the selection
                # and the scores are copied once, at the end of the chunk (a copy
                # made here would sit next to the graph's through every step). The
                # sparse steps read the graph's selection in place.
                if mode == "sparse":
                    result.selection = rest.pop(0)
                    selection_is_a_buffer = runner.reuses_outputs
                result.scores = rest.pop(0) if keep_scores else None
                scores_are_a_buffer = keep_scores and runner.reuses_outputs
            else:
                v_f, v_a = self._runner("sparse")(step, step.inputs(x_f, x_a, sigma, cached))
            if full and mode != "dense":
                full_steps.append(k)
                if mode == "profile":  # each step keeps its own scores: that copy is the result's too
                    if scores_are_a_buffer:
                        result.scores, scores_are_a_buffer = result.scores.clone(), False
                    result.step_scores.append(result.scores)
                if mode == "sparse":
                    step = self.build_sparse_step(ctx, result.selection)
                    cached = v_f
            if trace:
                # Copies: a replayed graph overwrites its outputs (v_f, v_a, and the
                # full step's v_f that is the cache) at its next replay.
                v_packed = None if full else ops.pack_tokens(v_f, step.plan.future_index, check_index=False)
                record = StepRecord(k, "full" if full else "sparse", float(sigma), v_f.clone(), v_a.clone(),
                                    v_packed, None if full else cached_record)
                result.records.append(record)
                if full:
                    cached_record = record.v_future  # equal to the cache the next sparse steps read
            x_f = euler_update(x_f, v_f, sigma, sigma_next)
            x_a = euler_update(x_a, v_a, sigma, sigma_next)
        if scores_are_a_buffer:
            result.scores = result.scores.clone()
        if selection_is_a_buffer:
            result.selection = result.selection.clone()
        result.actions, result.future, result.full_steps = x_a, x_f, tuple(full_steps)
        return result
