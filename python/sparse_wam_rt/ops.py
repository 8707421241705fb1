"""Typed wrappers over the compiled ``torch.ops.sparse_wam_rt`` kernels.

Every function checks its arguments first and raises a ``ValueError`` (bad
shape or value), ``TypeError`` (bad dtype), ``IndexError`` (an index value
out of range) or ``RuntimeError`` (device mismatch, backend missing) that
names the argument together with the expected and the actual shape, dtype or
device. The shape, dtype and device checks read tensor metadata only; the
index-value check of the packing ops (``check_index=True``, the default)
reads the index once from the device.

The same checks run inside the fake (meta) kernels registered at the end of
this module, so that ``torch.compile(fullgraph=True)`` traces through the
ops and reports bad shapes at trace time.

Shapes follow ``ALGORITHM.md`` (the team's contract; its formulas are
written out in :mod:`sparse_wam_rt.reference`): B batch, Nh/Nkv query/kv heads, H action
tokens, d head dim, F future frames, Ns tokens per frame, G = H / F queries
per frame, L layers. Floating inputs may be float32, float16 or bfloat16,
except ``lse`` (float32 only); ``k_fut`` must have ``q_act``'s dtype.
Arithmetic is float32 (float64 inside selection).

The ops are for inference and have no backward: with grad mode on, an input
that requires grad is refused by every op with a floating-point output
(``select_tokens`` returns int64 indices, which carry no gradient; run them
under ``torch.no_grad()`` or
``torch.inference_mode()``, as the engine does), rather than giving outputs
whose gradients would silently never reach it.
"""

from __future__ import annotations

import math

import torch

from . import _C  # noqa: F401  (loads the compiled kernels and op schemas)
from .reference import query_weights

__all__ = [
    "action_future_scores",
    "layer_quality",
    "select_tokens",
    "query_weights",
    "pack_tokens",
    "scatter_merge",
    "scatter_merge_",
]

#: The floating dtypes every kernel takes.
FLOAT_DTYPES = (torch.float32, torch.float16, torch.bfloat16)
_OPS = torch.ops.sparse_wam_rt


# --------------------------------------------------------------------------
# argument checks (shared by the wrappers and the fake kernels)
# --------------------------------------------------------------------------

def dtype_name(dtype: torch.dtype) -> str:
    """'float16' for torch.float16: dtypes as the project's messages spell them."""
    return str(dtype).replace("torch.", "")


def _tensor(name: str, t, rank: int | None = None, dtypes=None) -> None:
    if not isinstance(t, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(t).__name__}")
    if rank is not None and t.dim() != rank:
        raise ValueError(f"{name} must have {rank} dims, got shape {tuple(t.shape)}")
    if dtypes is not None and t.dtype not in dtypes:
        names = ", ".join(dtype_name(d) for d in dtypes)
        raise TypeError(f"{name} must have dtype in ({names}), got {dtype_name(t.dtype)}")


def _same_device(**tensors) -> None:
    items = [(n, t) for n, t in tensors.items() if t is not None]
    first_name, first = items[0]
    for name, t in items[1:]:
        if t.device != first.device:
            raise RuntimeError(
                f"{name} is on {t.device} but {first_name} is on {first.device}: "
                "all tensors of one call must be on the same device")


def _int(name: str, v, minimum: int = 0) -> None:
    if isinstance(v, bool) or not isinstance(v, int):
        raise TypeError(f"{name} must be an int, got {type(v).__name__}")
    if v < minimum:
        raise ValueError(f"{name} must be >= {minimum}, got {v}")


def _check_scores_args(q_act, k_fut, lse, alpha, scale, visible) -> tuple[int, int, int]:
    """Validates action_future_scores' arguments; returns (B, F, Ns)."""
    _tensor("q_act", q_act, 4, FLOAT_DTYPES)
    _tensor("k_fut", k_fut, 4, FLOAT_DTYPES)
    # float32 only (ALGORITHM.md): a 16-bit lse shifts every exp(logit - lse) of its row,
    # by up to 1 % in bfloat16.
    _tensor("lse", lse, 3, (torch.float32,))
    _tensor("alpha", alpha, 2, FLOAT_DTYPES)
    if visible is not None:
        _tensor("visible", visible, 2, (torch.bool,))
    _same_device(q_act=q_act, k_fut=k_fut, lse=lse, alpha=alpha, visible=visible)
    B, Nh, H, d = q_act.shape
    if k_fut.dtype != q_act.dtype:
        raise TypeError(f"k_fut dtype {dtype_name(k_fut.dtype)} must match q_act dtype {dtype_name(q_act.dtype)}")
    if k_fut.shape[0] != B or k_fut.shape[3] != d:
        raise ValueError(
            f"k_fut must have shape (B={B}, Nkv, F*Ns, d={d}), got {tuple(k_fut.shape)}")
    Nkv, FNs = k_fut.shape[1], k_fut.shape[2]
    if Nkv < 1 or Nh % Nkv != 0:
        raise ValueError(f"query heads Nh={Nh} (q_act dim 1) must be a multiple of kv heads "
                         f"Nkv={Nkv} (k_fut dim 1)")
    if tuple(lse.shape) != (B, Nh, H):
        raise ValueError(f"lse must have shape (B, Nh, H) = {(B, Nh, H)}, got {tuple(lse.shape)}")
    F, G = alpha.shape
    if F < 1 or H % F != 0:
        raise ValueError(f"action horizon H={H} (q_act dim 2) must be divisible by the number "
                         f"of future frames F={F} (alpha dim 0)")
    if G != H // F:
        raise ValueError(f"alpha must have shape (F, H/F) = {(F, H // F)}, got {tuple(alpha.shape)}")
    if FNs % F != 0 or FNs == 0:
        raise ValueError(f"k_fut dim 2 (F*Ns) = {FNs} must be a positive multiple of F={F}")
    if visible is not None and tuple(visible.shape) != (H, FNs):
        raise ValueError(f"visible must have shape (H, F*Ns) = {(H, FNs)}, got {tuple(visible.shape)}")
    if scale is not None and (isinstance(scale, bool) or not isinstance(scale, (int, float))):
        raise TypeError(f"scale must be a float or None, got {type(scale).__name__}")
    if scale is not None and not (math.isfinite(scale) and scale > 0):
        raise ValueError(f"scale must be finite and > 0 (a softmax scale, d ** -0.5 by default), got {scale}")
    if min(B, Nh, H, d) < 1:
        raise ValueError(f"q_act must have no empty dimension, got shape {tuple(q_act.shape)}")
    return B, F, FNs // F


def _check_scores_tensor(scores) -> None:
    _tensor("scores", scores, 4, FLOAT_DTYPES)
    if min(scores.shape) < 1:
        raise ValueError(f"scores (B, L, F, Ns) must have no empty dimension, got {tuple(scores.shape)}")


def _check_select_args(scores, core, anchors, informative_layers, cv_penalty) -> None:
    _check_scores_tensor(scores)
    _int("core", core)
    _int("anchors", anchors)
    _int("informative_layers", informative_layers, 1)
    Ns = scores.shape[3]
    if core + anchors > Ns:
        raise ValueError(f"core + anchors = {core} + {anchors} = {core + anchors} exceeds "
                         f"tokens per frame Ns={Ns} (scores dim 3)")
    if isinstance(cv_penalty, bool) or not isinstance(cv_penalty, (int, float)):
        raise TypeError(f"cv_penalty must be a float, got {type(cv_penalty).__name__}")
    if not cv_penalty >= 0.0 or cv_penalty == float("inf"):
        raise ValueError(f"cv_penalty must be finite and >= 0, got {cv_penalty}")


def _check_index(index, batch: int, name_batch: str) -> None:
    _tensor("index", index, 2)
    if index.dtype not in (torch.int64, torch.int32):
        raise TypeError(f"index must have dtype int64 or int32, got {dtype_name(index.dtype)}")
    if index.shape[0] != batch:
        raise ValueError(f"index batch {index.shape[0]} must match {name_batch} batch {batch}")


def _is_fake(t: torch.Tensor) -> bool:
    """A FakeTensor (FakeTensorMode, export): it has no values to read."""
    return isinstance(t, torch._subclasses.FakeTensor)


def _check_index_values(index, n: int, distinct: bool) -> None:
    """Eager-only value check (one device read on the GPU); skipped under
    tracing, for meta and fake tensors, and under CUDA-graph capture, where
    the caller vouches for the index."""
    if index.numel() == 0 or torch.compiler.is_compiling() or index.is_meta or _is_fake(index):
        return
    if index.device.type == "cuda" and torch.cuda.is_current_stream_capturing():
        return
    lo, hi = int(index.min()), int(index.max())
    if lo < 0 or hi >= n:
        raise IndexError(f"index values must lie in [0, {n}), got min {lo} and max {hi}")
    if distinct and index.shape[1] > 1:
        ordered = index.sort(dim=1).values
        repeats = (ordered[:, 1:] == ordered[:, :-1]).any(dim=1)
        if bool(repeats.any()):
            row = int(repeats.nonzero()[0, 0])
            raise ValueError(f"index must hold distinct values in each row; row {row} repeats a value")


def _check_pack_args(x, index) -> None:
    _tensor("x", x, 3, FLOAT_DTYPES)
    _check_index(index, x.shape[0], "x")
    _same_device(x=x, index=index)


def _check_merge_args(packed, cached, index) -> None:
    _tensor("packed", packed, 3, FLOAT_DTYPES)
    _tensor("cached", cached, 3, FLOAT_DTYPES)
    _tensor("index", index, 2)
    _same_device(packed=packed, cached=cached, index=index)
    if packed.dtype != cached.dtype:
        raise TypeError(f"packed dtype {dtype_name(packed.dtype)} must match cached dtype {dtype_name(cached.dtype)}")
    B, N, D = cached.shape
    if packed.shape[0] != B or packed.shape[2] != D:
        raise ValueError(f"packed must have shape (B={B}, M, D={D}), got {tuple(packed.shape)}")
    _check_index(index, B, "cached")
    if index.shape[1] != packed.shape[1]:
        raise ValueError(f"index must have shape (B, M) = {(B, packed.shape[1])}, got {tuple(index.shape)}")
    if index.shape[1] > N:
        raise ValueError(f"index selects M={index.shape[1]} rows but cached has only N={N}")


def _kernel_devices(op: str) -> frozenset:
    return frozenset(dev for dev, key in (("cpu", "CPU"), ("cuda", "CUDA"))
                     if torch._C._dispatch_has_kernel_for_dispatch_key(f"sparse_wam_rt::{op}", key))


# Which device types have compiled kernels, per op: fixed once the library is
# loaded, so it is read once here (and stays a constant for torch.compile).
_KERNEL_DEVICES = {op: _kernel_devices(op) for op in
                   ("action_future_scores", "layer_quality", "select_tokens", "pack_tokens",
                    "scatter_merge", "scatter_merge_")}


def cuda_kernels_built() -> bool:
    """True when this build of the extension registered its CUDA kernels."""
    return all("cuda" in devs for devs in _KERNEL_DEVICES.values())


def _require_backend(op: str, t: torch.Tensor) -> None:
    # Meta tensors take the fake kernels below (shapes only), on every build.
    if t.device.type != "meta" and t.device.type not in _KERNEL_DEVICES[op]:
        raise RuntimeError(
            f"sparse_wam_rt.{op}: no kernel for device {t.device} in this build "
            f"(CUDA kernels built: {cuda_kernels_built()}); use sparse_wam_rt.reference.{op} "
            "or rebuild with SPARSE_WAM_RT_CUDA=ON on a machine with a CUDA torch")


def _inference_only(op: str, **tensors) -> None:
    """Refuses inputs that autograd would track: none of the ops has a backward."""
    if not torch.is_grad_enabled():
        return
    tracked = [name for name, t in tensors.items() if t is not None and t.requires_grad]
    if tracked:
        raise RuntimeError(
            f"sparse_wam_rt.{op}: {', '.join(tracked)} requires grad, and the op has no backward "
            "(it is for inference); call it under torch.no_grad() or torch.inference_mode(), or "
            "pass detached tensors")


# --------------------------------------------------------------------------
# public ops
# --------------------------------------------------------------------------

def action_future_scores(q_act, k_fut, lse, alpha, *, scale=None, visible=None) -> torch.Tensor:
    """Frame-aligned action-to-future attention mass of one layer.

    Reuses the attention's own log-sum-exp: no attention matrix, no value
    product.

    Args:
        q_act: (B, Nh, H, d) float32/float16/bfloat16, action queries after
            q-norm and RoPE. Any strides.
        k_fut: (B, Nkv, F*Ns, d), same dtype, future-frame keys, frame-major;
            Nh must be a multiple of Nkv (GQA: head h reads kv head
            ``h // (Nh // Nkv)``). Any strides.
        lse: (B, Nh, H) float32, natural-log log-sum-exp of each action query
            over all keys it attends to. Any strides.
        alpha: (F, G) query weights with G = H / F (see ``query_weights``):
            non-negative, rows summing to 1; their values are not checked
            (that would read the device).
        scale: softmax scale; default ``d ** -0.5``.
        visible: optional bool (H, F*Ns) visibility of future keys to action
            queries; masked keys contribute 0.

    Returns:
        float32 (B, F, Ns).
    """
    _check_scores_args(q_act, k_fut, lse, alpha, scale, visible)
    _inference_only("action_future_scores", q_act=q_act, k_fut=k_fut, lse=lse, alpha=alpha)
    _require_backend("action_future_scores", q_act)
    s = float(q_act.shape[-1] ** -0.5 if scale is None else scale)
    return _OPS.action_future_scores(q_act, k_fut, lse, alpha, s, visible)


def layer_quality(scores):
    """Per-layer quality ``Q = R * (1 - E)`` from scores (B, L, F, Ns).

    Args:
        scores: (B, L, F, Ns) float32/float16/bfloat16, contiguous or not
            (``action_future_scores`` of every layer, stacked on dim 1).
            Negative and non-finite entries count as 0.

    Returns:
        ``(R, E, Q)``, each float32 (B, L): attention mass per frame, its
        normalised entropy, and the quality (float64 inside).
    """
    _check_scores_tensor(scores)
    _inference_only("layer_quality", scores=scores)
    _require_backend("layer_quality", scores)
    return tuple(_OPS.layer_quality(scores))


def select_tokens(scores, *, core: int, anchors: int, informative_layers: int = 6,
                  cv_penalty: float = 1.0) -> torch.Tensor:
    """Frame-specific core tokens plus shared spatial anchors.

    Args:
        scores: (B, L, F, Ns) per-layer scores (``action_future_scores`` of
            every layer, stacked on dim 1); float32/float16/bfloat16.
            Negative and non-finite entries count as 0.
        core: Kc >= 0, core tokens per frame.
        anchors: Ks >= 0, shared anchor positions per frame; core + anchors
            must not exceed Ns.
        informative_layers: K_layer >= 1, layers of largest quality used for
            the core score (all layers if >= L).
        cv_penalty: lambda >= 0 of the anchor key ``mu / (1 + lambda CV)``.

    Returns:
        int64 (B, F, core + anchors): kept positions of each frame, sorted
        ascending; the ``anchors`` shared positions are the same in every
        frame. Ties go to the smaller index.
    """
    _check_select_args(scores, core, anchors, informative_layers, cv_penalty)
    _require_backend("select_tokens", scores)
    return _OPS.select_tokens(scores, core, anchors, informative_layers, float(cv_penalty))


def pack_tokens(x, index, *, check_index: bool = True) -> torch.Tensor:
    """Gather rows: ``out[b, m] = x[b, index[b, m]]``.

    Args:
        x: (B, N, D) float32/float16/bfloat16 (rows contiguous in D is
            fastest; any strides accepted).
        index: (B, M) int64 or int32, values in [0, N).
        check_index: verify the index range in eager mode (one device read
            on the GPU); the engine's hot path passes indices it built itself
            and skips it.

    Returns:
        (B, M, D), dtype of x, contiguous.
    """
    _check_pack_args(x, index)
    _inference_only("pack_tokens", x=x)
    if check_index:
        _check_index_values(index, x.shape[1], distinct=False)
    _require_backend("pack_tokens", x)
    return _OPS.pack_tokens(x, index)


def scatter_merge(packed, cached, index, *, check_index: bool = True) -> torch.Tensor:
    """``cached`` with rows ``index`` replaced by ``packed`` (a new tensor).

    The velocity merge of Pilot's sparse steps: recomputed rows from the
    packed forward, cached velocities everywhere else.

    Args:
        packed: (B, M, D) float32/float16/bfloat16.
        cached: (B, N, D), same dtype; not modified.
        index: (B, M) int64 or int32, distinct values in [0, N) per row. The
            CPU kernel always checks both; on the GPU, ``check_index`` does,
            and without it an out-of-range value is ignored and a row that a
            repeated value targets takes the packed row of the largest m.
        check_index: verify range and distinctness in eager mode (one device
            read on the GPU); see ``pack_tokens``.

    Returns:
        (B, N, D), dtype of cached, contiguous.
    """
    _check_merge_args(packed, cached, index)
    _inference_only("scatter_merge", packed=packed, cached=cached)
    if check_index:
        _check_index_values(index, cached.shape[1], distinct=True)
    _require_backend("scatter_merge", cached)
    return _OPS.scatter_merge(packed, cached, index)


def scatter_merge_(packed, cached, index, *, check_index: bool = True) -> torch.Tensor:
    """:func:`scatter_merge` written into ``cached`` itself: its rows ``index``
    become ``packed``, the others stay as they are.

    Pilot's sparse steps merge this way: no step reads the cache's kept rows
    (each rewrites them), so the merged velocity can be the cache itself.
    Only the M kept rows move (read from packed, written into cached), where
    the functional merge writes all N rows of a new tensor.

    Args:
        packed: (B, M, D) float32/float16/bfloat16. It may share memory
            with cached (say, a view of it): it is then copied first, so the
            merge reads it as it was before the call.
        cached: (B, N, D), same dtype; modified in place (any strides).
        index: (B, M) int64 or int32, distinct values in [0, N) per row. The
            CPU kernel always checks both; on the GPU, ``check_index`` does
            (see ``pack_tokens``), and without it an out-of-range row is
            skipped and a row that a repeated value targets ends up with
            unspecified contents (the writes race).
        check_index: verify range and distinctness in eager mode.

    Returns:
        ``cached``.
    """
    _check_merge_args(packed, cached, index)
    _inference_only("scatter_merge_", packed=packed, cached=cached)
    if check_index:
        _check_index_values(index, cached.shape[1], distinct=True)
    _require_backend("scatter_merge_", cached)
    _OPS.scatter_merge_(packed, cached, index)  # bumps cached's version (registration.cpp)
    return cached


# --------------------------------------------------------------------------
# fake kernels: output metadata for torch.compile / meta tensors
# --------------------------------------------------------------------------

@torch.library.register_fake("sparse_wam_rt::action_future_scores")
def _(q_act, k_fut, lse, alpha, scale, visible):
    B, F, Ns = _check_scores_args(q_act, k_fut, lse, alpha, scale, visible)
    return q_act.new_empty((B, F, Ns), dtype=torch.float32)


@torch.library.register_fake("sparse_wam_rt::layer_quality")
def _(scores):
    _check_scores_tensor(scores)
    B, L = scores.shape[:2]
    return tuple(scores.new_empty((B, L), dtype=torch.float32) for _ in range(3))


@torch.library.register_fake("sparse_wam_rt::select_tokens")
def _(scores, core, anchors, informative_layers, cv_penalty):
    _check_select_args(scores, core, anchors, informative_layers, cv_penalty)
    B, _, F, _ = scores.shape
    return scores.new_empty((B, F, core + anchors), dtype=torch.int64)


@torch.library.register_fake("sparse_wam_rt::pack_tokens")
def _(x, index):
    _check_pack_args(x, index)
    return x.new_empty((x.shape[0], index.shape[1], x.shape[2]))


@torch.library.register_fake("sparse_wam_rt::scatter_merge")
def _(packed, cached, index):
    _check_merge_args(packed, cached, index)
    return torch.empty_like(cached, memory_format=torch.contiguous_format)


@torch.library.register_fake("sparse_wam_rt::scatter_merge_")
def _(packed, cached, index):
    _check_merge_args(packed, cached, index)
