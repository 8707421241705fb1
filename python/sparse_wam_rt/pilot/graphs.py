"""Execution backends for fixed-shape steps: eager, CUDA graphs, torch.compile.

A Sparse-WAM sparse step has the same sequence length at every step of every
chunk, so it can be recorded once as a CUDA graph and replayed: the replay
launches the whole forward with one call, which matters most where an H100 is
under-used (a few hundred tokens). The dense baseline gets the same treatment,
so that speedups compare like with like.

``StaticStep`` wraps a function of tensors. It reads its inputs from static
buffers with the shapes seen at construction; each call checks the new
inputs against them (shape, dtype, device: a mismatch is an error, never a
silent re-record), copies them in, and replays. On the CPU (or with
``capture=False``) it runs the function directly but keeps the same checks and
buffer refresh, so that the logic is testable without a GPU.

The buffers come from a :class:`StaticBuffers` bank, which several steps can
share: a tensor that seeds the buffers of two steps (the chunk's context, fed
to the full step and to the sparse step) gets one buffer, and a buffer that
already holds a given tensor is not copied into again. That is how a chunk
copies its per-chunk tensors once and its per-step tensors once per step,
without the steps knowing which inputs are which. Inputs copied at every
call (the latents) share one buffer per position and shape across the
bank's steps, and a recorded step's output that a later step takes as input
(the full step's velocity, the sparse step's cache) is read in place: no
buffer of its own, no copy.
"""

from __future__ import annotations

import dataclasses
import weakref

from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import torch
from torch.utils import _pytree as pytree

__all__ = ["BACKENDS", "resolve_backend", "StaticBuffers", "StaticStep", "TensorTree", "compile_step",
           "WeightAddresses", "CaptureDeviceError", "capture_device_problem"]

#: Execution backends a user can ask for. ``"auto"`` picks the fastest that
#: works on the device: compile+graphs on a GPU (the engine falls back to
#: graphs for a step that fails to compile), eager on the CPU.
BACKENDS = ("auto", "eager", "graphs", "compile", "compile+graphs")


def resolve_backend(backend: str, device: torch.device | str) -> str:
    """Turns ``"auto"`` into a concrete backend for ``device`` and checks the name.

    CUDA graphs need a CUDA device: asking for them elsewhere is an error.
    On a GPU, dense and sparse steps both ran fastest compiled and replayed
    (H100, cosmos3-edge per chunk: dense 176.2 ms against 242.5 ms with graphs
    alone, Sparse-WAM 125.8 ms against 170.8 ms; nano and fastwam-joint dense
    likewise, ``bench/results/HISTORY.md``, 2026-12-15). The price is compile time at
    the first chunk: one to two and a half minutes per compiled step shape
    there.
    """
    if backend not in BACKENDS:
        raise ValueError(f"backend must be one of {BACKENDS}, got {backend!r}")
    device = torch.device(device)
    if backend == "auto":
        return "compile+graphs" if device.type == "cuda" else "eager"
    if "graphs" in backend and device.type != "cuda":
        raise ValueError(f"backend {backend!r} needs a CUDA device, got {device}")
    return backend


# A CUDA graph reads the model's weights at the addresses it was recorded with.
# Weights copied in place (load_state_dict, copy_) keep them; a parameter or
# submodule assigned anew, or a model moved or cast (new storage under the
# same Parameter objects), does not. Registrations are counted process-wide
# (three hooks, installed at the first WeightAddresses), so the per-chunk
# check walks a cached list of tensor slots, not the module tree.
_registrations = [0]
_registration_hooks: list = []


def _count_registration(*args) -> None:
    _registrations[0] += 1


class WeightAddresses:
    """The storage addresses of a model's parameters and buffers, as recorded
    CUDA graphs read them.

    ``moved()`` says whether any changed since its previous call (a tensor
    replaced, moved, cast or re-registered, or swapped straight into a
    module's ``_parameters``/``_buffers``, as accelerate does). One check
    reads each slot and one ``data_ptr()`` per tensor; the slots are listed
    again only after some module registration in the process.
    """

    def __init__(self, model: torch.nn.Module):
        if not _registration_hooks:
            from torch.nn.modules import module as nn_module
            _registration_hooks.extend(hook(_count_registration) for hook in (
                nn_module.register_module_parameter_registration_hook,
                nn_module.register_module_buffer_registration_hook,
                nn_module.register_module_module_registration_hook))
        self.model = model
        self._seen = None  # _registrations[0] when the slots were listed
        self._recorded = None

    def _current(self):
        if self._seen != _registrations[0]:
            # (owner dict, name) of every tensor; not the tensors themselves, so
            # that a tensor swapped into its slot is seen and the old one freed.
            self._slots = [(slots, name) for m in self.model.modules()
                           for slots in (m._parameters, m._buffers) for name, t in slots.items() if t is not None]
            self._seen = _registrations[0]
        tensors = [slots.get(name) for slots, name in self._slots]
        try:  # map over the C method: a third of the cost of a per-tensor Python loop
            addresses = list(map(torch.Tensor.data_ptr, tensors))
        except TypeError:  # a slot emptied (None)
            addresses = None
        # A cast or a move allocates new storage while the old is alive, so its address differs too.
        return list(map(id, tensors)), addresses

    def moved(self) -> bool:
        """Whether any address changed since the previous call (False at the first)."""
        now = self._current()
        moved, self._recorded = self._recorded is not None and now != self._recorded, now
        return moved


def compile_step(fn: Callable) -> Callable:
    """``torch.compile(fullgraph=True)`` with static shapes: the sparse and
    dense steps never change shape within a policy, so no dynamic shapes."""
    return torch.compile(fn, fullgraph=True, dynamic=False)


@dataclass(frozen=True)
class _Spec:
    shape: tuple
    dtype: torch.dtype
    device: torch.device


def _flat_tensors(name: str, values: Sequence) -> list[torch.Tensor]:
    for i, v in enumerate(values):
        if not isinstance(v, torch.Tensor):
            raise TypeError(f"{name}[{i}] must be a tensor, got {type(v).__name__}")
    return list(values)


class TensorTree:
    """A nested value split into its tensors and the rest (its *structure*).

    Understands tensors, lists, tuples (named ones too), mappings (rebuilt as
    dicts) and dataclass instances (rebuilt from their ``__init__`` fields);
    any other leaf must be a constant (``None``, bool, int, float, str,
    dtype, device), kept in the structure, unless ``opaque_leaves`` keeps
    every other object too, as it is (a step's context, whose extras may be
    anything the forward needs). That is what a function of tensors needs of
    a condition object or a :class:`~sparse_wam_rt.adapters.TokenContext`:
    its tensors as a flat list, and a way back.

    Attributes:
        tensors: the tensors, depth first, in field/key/item order.
        structure: a hashable description of everything else; two values
            with equal structures differ only in their tensors.
        count: how many tensors :meth:`rebuild` takes.
    """

    _CONSTANTS = (type(None), bool, int, float, str, torch.dtype, torch.device)

    def __init__(self, value: Any, *, what: str = "value", opaque_leaves: bool = False):
        self.tensors: list[torch.Tensor] = []
        self._opaque_leaves = opaque_leaves
        self.structure = self._strip(value, what)
        self.count = len(self.tensors)

    def shell(self) -> "TensorTree":
        """A copy without the tensors (it can still :meth:`rebuild`): what a
        long-lived object keeps, so as not to keep one call's tensors alive."""
        shell = object.__new__(TensorTree)
        shell.tensors, shell.structure, shell.count = [], self.structure, self.count
        shell._opaque_leaves = self._opaque_leaves
        return shell

    def _strip(self, v, where):
        if isinstance(v, torch.Tensor):
            self.tensors.append(v)
            return ("tensor",)
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            fields = tuple(f.name for f in dataclasses.fields(v) if f.init)
            return ("dataclass", type(v), tuple((n, self._strip(getattr(v, n), f"{where}.{n}")) for n in fields))
        if isinstance(v, tuple) and hasattr(v, "_fields"):
            return ("namedtuple", type(v), tuple(self._strip(x, f"{where}.{n}") for n, x in zip(v._fields, v)))
        if isinstance(v, (list, tuple)):  # rebuilt as its own type (a torch.Size stays one)
            return ("sequence", type(v), tuple(self._strip(x, f"{where}[{i}]") for i, x in enumerate(v)))
        if isinstance(v, Mapping):
            return ("dict", tuple((k, self._strip(x, f"{where}[{k!r}]")) for k, x in v.items()))
        if self._opaque_leaves or isinstance(v, self._CONSTANTS):
            return ("constant", v)
        raise TypeError(f"{where}: a {type(v).__name__} is neither a tensor nor a container of tensors "
                        "(list, tuple, mapping, dataclass) nor a constant")

    def difference(self, other: "TensorTree", where: str = "value") -> str | None:
        """Where ``other``'s structure first differs from this one's, as
        ``"path: old -> new"`` (paths from ``where``), or ``None`` where they
        are equal: two values then differ only in their tensors."""
        return _first_difference(self.structure, other.structure, where)

    def rebuild(self, tensors: Sequence[torch.Tensor]) -> Any:
        """The value with ``tensors`` (one per :attr:`tensors` entry, in order) in place of its own."""
        if len(tensors) != self.count:
            raise ValueError(f"TensorTree.rebuild: {self.count} tensors expected, got {len(tensors)}")
        return self._build(self.structure, iter(tensors))

    @classmethod
    def _build(cls, node, tensors):
        kind = node[0]
        if kind == "tensor":
            return next(tensors)
        if kind == "constant":
            return node[1]
        if kind == "dataclass":
            return node[1](**{n: cls._build(x, tensors) for n, x in node[2]})
        if kind == "namedtuple":
            return node[1](*(cls._build(x, tensors) for x in node[2]))
        if kind == "dict":
            return {k: cls._build(x, tensors) for k, x in node[1]}
        return node[1](cls._build(x, tensors) for x in node[2])  # a list, tuple or subclass


def _same_constant(a, b) -> bool:
    if a is b:
        return True
    try:
        return bool(a == b)  # an opaque leaf may compare in ways bool() refuses (arrays): then "changed"
    except Exception:
        return False


def _describe(node) -> str:
    kind = node[0]
    if kind == "constant":
        return repr(node[1])
    return "a tensor" if kind == "tensor" else f"a {node[1].__name__ if kind != 'dict' else 'dict'}"


def _first_difference(a, b, where: str) -> str | None:
    """The first leaf, depth first, where two TensorTree structures differ."""
    kind = a[0]
    if kind != b[0] or (kind in ("dataclass", "namedtuple", "sequence") and a[1] is not b[1]):
        return f"{where}: {_describe(a)} -> {_describe(b)}"
    if kind == "tensor":
        return None
    if kind == "constant":
        return None if _same_constant(a[1], b[1]) else f"{where}: {a[1]!r} -> {b[1]!r}"
    if kind == "dataclass" or kind == "dict":
        items_a, items_b = (a[2], b[2]) if kind == "dataclass" else (a[1], b[1])
        keys_a, keys_b = [k for k, _ in items_a], [k for k, _ in items_b]
        if keys_a != keys_b:
            return f"{where}: fields/keys {keys_a} -> {keys_b}"
        for (k, x), (_, y) in zip(items_a, items_b):
            found = _first_difference(x, y, f"{where}.{k}" if kind == "dataclass" else f"{where}[{k!r}]")
            if found:
                return found
        return None
    if len(a[2]) != len(b[2]):
        return f"{where}: {len(a[2])} items -> {len(b[2])}"
    for i, (x, y) in enumerate(zip(a[2], b[2])):
        found = _first_difference(x, y, f"{where}[{i}]")
        if found:
            return found
    return None


class StaticBuffers:
    """Static input buffers, shared by the :class:`StaticStep` s of one engine.

    ``adopt(t)`` gives the buffer for an example input: a new clone, or the
    buffer that ``t`` itself (the same tensor object) seeded before.
    ``fill(buf, t)`` copies ``t`` into ``buf`` unless ``buf`` already holds
    it: the last tensor copied in (or adopted) was this very object, in the
    current *epoch*. The owner promises that a tensor passed as a skippable
    input is not modified within an epoch (the engine starts one per chunk:
    the chunk's context is fixed for its steps); inputs that change at every
    call are filled with ``always=True``. Steps that share buffers must be
    replayed one after the other, each after its own ``fill``: that is what the
    engine does on one stream.
    """

    def __init__(self):
        self._seeded: list[tuple[weakref.ref, torch.Tensor]] = []
        self._holds: dict[int, tuple[weakref.ref, int]] = {}  # id(buffer) -> (source, epoch)
        self._per_call_buffers: dict[tuple, torch.Tensor] = {}  # (position, shape, dtype, device) -> buffer
        self._outputs: dict[int, weakref.ref] = {}  # id -> a recorded step's output, read in place
        self.epoch = 0
        self.copies = 0  # tensors copied into buffers so far

    def new_epoch(self) -> None:
        """Forgets what the buffers hold: the next fill of every buffer copies."""
        self.epoch += 1

    def share_outputs(self, outputs: Sequence[torch.Tensor]) -> None:
        """Registers a recorded step's output tensors. They stay at their
        addresses (each replay rewrites them), so a later step of the bank that
        takes one as input reads it in place (:meth:`adopt` returns it)."""
        self._outputs.update((id(t), weakref.ref(t)) for t in outputs)

    def is_output(self, t: torch.Tensor) -> bool:
        """Whether ``t`` is a recorded step's output (:meth:`share_outputs`)."""
        ref = self._outputs.get(id(t))
        return ref is not None and ref() is t

    def adopt(self, t: torch.Tensor, *, private: bool = False, per_call_position: int | None = None) -> torch.Tensor:
        """The static buffer for example input ``t``.

        A registered output (:meth:`share_outputs`) is its own buffer. Else
        with ``per_call_position`` (an input copied at every call), the bank's
        buffer for that position and ``t``'s shape/dtype/device: steps replay
        one after the other, each after filling it, so they can share it.
        Else the buffer ``t`` seeded before, if any. ``private``: a new buffer,
        shared with nobody.
        """
        if not private:
            if self.is_output(t):
                return t
            if per_call_position is not None:
                key = (per_call_position, tuple(t.shape), t.dtype, t.device)
                if key not in self._per_call_buffers:
                    self._per_call_buffers[key] = t.detach().clone()
                return self._per_call_buffers[key]
            for source, buf in self._seeded:
                if source() is t:
                    return buf
        buf = t.detach().clone()
        if not private:
            self._seeded.append((weakref.ref(t), buf))
        self._holds[id(buf)] = (weakref.ref(t), self.epoch)
        return buf

    def fill(self, buf: torch.Tensor, t: torch.Tensor, *, always: bool = False) -> None:
        """Makes ``buf`` hold ``t``'s values (shapes checked by the caller).

        ``always``: copy even if ``buf`` holds ``t`` from this epoch already.
        """
        if buf.data_ptr() == t.data_ptr():
            return
        held = self._holds.get(id(buf))
        if not always and held is not None and held[0]() is t and held[1] == self.epoch:
            return
        buf.copy_(t)
        self._holds[id(buf)] = (weakref.ref(t), self.epoch)
        self.copies += 1


_WARMUP_STREAMS: dict = {}


class CaptureDeviceError(RuntimeError):
    """A CUDA graph asked for on a device that this process cannot capture on
    (:func:`capture_device_problem`). Not a compile failure: no fallback
    helps, since graphs without compile would capture on the same stream."""


def capture_device_problem(inputs_device: int, current_device: int, capture_stream_device: int | None) -> str | None:
    """Why a CUDA graph of tensors on ``cuda:<inputs_device>`` cannot be captured
    here, or ``None`` if it can.

    ``torch.cuda.graph`` captures on one stream of the process, made on
    whichever device was current at the first capture
    (``capture_stream_device``, ``None`` before it); kernels on another
    device's tensors go to that device's own stream, so the graph would be
    recorded empty and its replays would leave stale outputs. The graphs
    backends therefore need the model's device to be the current one, at every
    capture of the process.
    """
    if inputs_device != current_device:
        return (f"the step's tensors are on cuda:{inputs_device} but the current device is cuda:{current_device}: "
                f"call torch.cuda.set_device({inputs_device}) before running the graphs backends")
    if capture_stream_device is not None and capture_stream_device != inputs_device:
        return (f"this process captured its first CUDA graph on cuda:{capture_stream_device}, and torch captures every "
                f"later one on that device's stream; graphs of tensors on cuda:{inputs_device} would be empty "
                "(one device per process for the graphs backends)")
    return None


def _warmup_stream(device: torch.device):
    """One side stream per device for every StaticStep's warm-up: libraries keep
    per-stream state (a cuBLAS workspace of tens of MB per stream on Hopper),
    so a new stream per recorded step would cost memory that stays allocated."""
    index = torch.device(device).index
    key = torch.cuda.current_device() if index is None else index
    if key not in _WARMUP_STREAMS:
        _WARMUP_STREAMS[key] = torch.cuda.Stream(device=key)
    return _WARMUP_STREAMS[key]


class StaticStep:
    """A fixed-shape step ``fn(*inputs) -> tensor or tuple of tensors``, replayed.

    Args:
        fn: the step; pure function of its tensor inputs (module parameters
            and buffers captured by closure are fine: graphs read them in place).
        example_inputs: tensors with the shapes/dtypes/devices every later call
            uses; they seed the static buffers.
        capture: record a CUDA graph (needs CUDA tensors). ``False`` runs ``fn``
            eagerly with the same checks.
        warmup: eager runs before capture (lets lazy initialisation, cuBLAS
            handles and torch.compile's first call happen outside the graph).
        pool: optional graph memory pool shared with other StaticSteps.
        buffers: a :class:`StaticBuffers` bank shared with other StaticSteps
            (default: a bank of its own).
        per_call_inputs: how many leading inputs change at every call: always
            copied in; the rest are skipped when their buffer holds them in
            the bank's current epoch (see :class:`StaticBuffers`). Default:
            every input is copied at every call.

    Outputs of a captured step live in static buffers that the next replay
    overwrites: clone them if they must outlive it.
    """

    def __init__(self, fn: Callable, example_inputs: Sequence[torch.Tensor], *, capture: bool,
                 warmup: int = 2, pool=None, buffers: StaticBuffers | None = None,
                 per_call_inputs: int | None = None):
        inputs = _flat_tensors("example_inputs", example_inputs)
        self._fn = fn
        self._specs = [_Spec(tuple(t.shape), t.dtype, t.device) for t in inputs]
        self.buffers = StaticBuffers() if buffers is None else buffers
        self._static: list[torch.Tensor] = []
        self._per_call = len(inputs) if per_call_inputs is None else int(per_call_inputs)
        for i, t in enumerate(inputs):
            buf = self.buffers.adopt(t, per_call_position=i if i < self._per_call else None)
            if any(buf is b for b in self._static):
                # The same tensor in two input slots of one step: later calls may
                # pass different tensors there, so each slot needs its own buffer.
                buf = self.buffers.adopt(t, private=True)
            self._static.append(buf)
        # Slots whose buffer is another step's output (adopt returned the input
        # itself): they take no other tensor, since copying into one would
        # overwrite that step's result.
        self._in_place = [buf is t for buf, t in zip(self._static, inputs)]
        self.captured = bool(capture)
        self.replays = 0
        self._graph = None
        self._outputs = None
        if not self.captured:
            return
        if any(t.device.type != "cuda" for t in inputs):
            raise ValueError("StaticStep(capture=True) needs every example input on a CUDA device")
        capture_stream = torch.cuda.graph.default_capture_stream
        problem = capture_device_problem(inputs[0].device.index, torch.cuda.current_device(),
                                         None if capture_stream is None else capture_stream.device.index)
        if problem is not None:
            raise CaptureDeviceError(f"StaticStep(capture=True): {problem}")
        side = _warmup_stream(inputs[0].device)
        side.wait_stream(torch.cuda.current_stream())
        with torch.cuda.stream(side), torch.no_grad():
            for _ in range(max(warmup, 1)):
                fn(*self._static)
        torch.cuda.current_stream().wait_stream(side)
        self._graph = torch.cuda.CUDAGraph()
        with torch.cuda.graph(self._graph, pool=pool), torch.no_grad():
            self._outputs = fn(*self._static)
        self.buffers.share_outputs([t for t in pytree.tree_leaves(self._outputs)
                                    if isinstance(t, torch.Tensor)])

    @property
    def pool(self):
        """The graph's memory pool, to share with steps replayed in sequence."""
        return self._graph.pool() if self._graph is not None else None

    def refresh(self, *inputs: torch.Tensor) -> None:
        """Copies ``inputs`` into the static buffers after checking them."""
        inputs = _flat_tensors("inputs", inputs)
        if len(inputs) != len(self._specs):
            raise ValueError(f"StaticStep takes {len(self._specs)} inputs, got {len(inputs)}")
        for i, (t, spec) in enumerate(zip(inputs, self._specs)):
            if tuple(t.shape) != spec.shape or t.dtype != spec.dtype or t.device != spec.device:
                raise ValueError(
                    f"input {i} must be {spec.shape} {spec.dtype} on {spec.device} as at capture, "
                    f"got {tuple(t.shape)} {t.dtype} on {t.device}")
            if self._in_place[i] and t.data_ptr() != self._static[i].data_ptr():
                raise ValueError(f"input {i} reads a recorded step's output in place (the tensor it was "
                                 "recorded with); pass that output, got a different tensor")
        for i, (buf, t) in enumerate(zip(self._static, inputs)):
            self.buffers.fill(buf, t, always=i < self._per_call)

    def __call__(self, *inputs: torch.Tensor):
        self.refresh(*inputs)
        self.replays += 1
        if self._graph is None:
            with torch.no_grad():
                return self._fn(*self._static)
        self._graph.replay()
        return self._outputs

    def static_inputs(self) -> list[torch.Tensor]:
        """The static input buffers (passing one back as its own input skips its copy)."""
        return list(self._static)
