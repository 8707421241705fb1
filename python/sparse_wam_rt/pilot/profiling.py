"""Attention profiling on full steps (ALGORITHM.md section 1).

Inside each layer's attention the engine takes the action queries, the
future-frame keys and the log-sum-exp the attention itself produced, and
turns them into the frame-aligned scores ``S`` (B, F, Ns) with
``sparse_wam_rt.ops.action_future_scores``. No attention matrix is kept and
no extra forward runs.

Where the LSE comes from:

* CUDA, float16/bfloat16: the flash SDPA op
  ``aten._scaled_dot_product_flash_attention`` returns ``(out, logsumexp, ...)``:
  the block of queries holding the actions runs through it, so the output and
  the normaliser come from the same kernel call.
* elsewhere: the block runs through ``scaled_dot_product_attention`` and the
  LSE of the H action rows (conditional branch only) is computed over the keys
  they see: (B, Nh, H, N_keys) logits, far less than the attention of the
  whole sequence.
"""

from __future__ import annotations

import warnings

import torch
import torch.nn.functional as F

from .. import ops

__all__ = ["ScoreProfiler", "action_logsumexp", "attention_with_action_lse", "probe_flash_native_gqa"]


def action_logsumexp(q_act: torch.Tensor, keys: torch.Tensor, scale: float) -> torch.Tensor:
    """Row-wise log-sum-exp of the scaled logits of the action queries.

    Args:
        q_act: (B, Nh, H, d) action queries.
        keys: (B, Nkv, Nk, d) every key the action queries see (GQA: query head
            h reads kv head ``h // (Nh // Nkv)``).
        scale: softmax scale.

    Returns:
        float32 (B, Nh, H), natural log.
    """
    B, Nh, H, d = q_act.shape
    Nkv = keys.shape[1]
    # Heads h = kv * rep + r share kv head `kv`: fold them into the query rows
    # instead of repeating the keys.
    q = q_act.float().reshape(B, Nkv, (Nh // Nkv) * H, d)
    logits = torch.matmul(q, keys.float().transpose(-1, -2)) * scale
    return torch.logsumexp(logits, dim=-1).reshape(B, Nh, H)


#: (dtype, head dim) pairs the flash op failed on: they take the fallback
#: (attention plus the action rows' LSE computed apart) from then on. Per
#: pair, so that one model's unsupported head dim does not slow another's.
_flash_unsupported: set[tuple[torch.dtype, int]] = set()
#: Whether the flash op takes fewer kv heads than query heads (GQA) in this
#: build: ``None`` until an eager call has tried; a failure switches to
#: repeating k/v per query head. Traced code (torch.compile) cannot catch the
#: failure, so it reads k/v heads natively only once an eager call succeeded.
_flash_native_gqa: bool | None = None


def _kv_for_flash(k, v, rep: int):
    """k, v as the flash op takes them: as they are, or repeated per query head
    unless native GQA has been seen to work."""
    if rep == 1 or _flash_native_gqa is True:
        return k, v
    return k.repeat_interleave(rep, dim=1), v.repeat_interleave(rep, dim=1)


def _try_native_gqa(q, k, v, scale, cond_rows, a0, a1):
    """The first GQA call of the process: does this build's flash kernel take
    fewer kv heads than query heads? Sets ``_flash_native_gqa``; returns the
    call's result if it did, ``None`` if the op refused (an out-of-memory
    error is raised, not taken for a refusal)."""
    global _flash_native_gqa
    try:
        out = _flash_with_lse(q, k, v, scale, cond_rows, a0, a1)
    except RuntimeError as err:
        if not _is_unsupported(err):
            raise
        _flash_native_gqa = False
        return None
    _flash_native_gqa = True
    return out


def probe_flash_native_gqa(device: torch.device | str) -> bool | None:
    """Settles, before any tracing, whether the flash op takes GQA kv heads.

    ``torch.compile`` cannot catch the flash op's refusal, so traced code
    reads k/v heads natively only once an eager call has shown that it works
    (``_flash_native_gqa``); a process whose every step is compiled would
    otherwise repeat k/v per query head in every full step. The engine calls
    this before it compiles a step: on a CUDA device it makes one tiny eager
    GQA call (2 query heads on 1 kv head, bfloat16, head dim 64), once per
    process. Elsewhere it does nothing.

    Args:
        device: the device the steps will run on.

    Returns:
        The flag after the probe: ``True`` / ``False``, or ``None`` where the
        flash path does not apply (not CUDA) and nothing was tried.
    """
    device = torch.device(device)
    if device.type != "cuda" or _flash_native_gqa is not None:
        return _flash_native_gqa
    # Constant tensors: the answer does not depend on the values, and a random
    # draw would move the device's global generator under the user's noise.
    q = torch.ones(1, 2, 8, 64, device=device, dtype=torch.bfloat16)
    k = v = torch.ones(1, 1, 8, 64, device=device, dtype=torch.bfloat16)
    if _flash_capable(q):
        _try_native_gqa(q, k, v, 0.125, 1, 0, 1)
    return _flash_native_gqa


def _flash_with_lse(q, k, v, scale, cond_rows, a0, a1):
    """Flash attention and the float32 LSE (B, Nh, H) of the conditional branch's action rows."""
    out, lse = torch.ops.aten._scaled_dot_product_flash_attention(
        q, k, v, 0.0, False, return_debug_mask=False, scale=scale)[:2]
    return out, lse[:cond_rows, :, a0:a1].float()


def _flash_capable(q: torch.Tensor) -> bool:
    return (q.is_cuda and q.dtype in (torch.float16, torch.bfloat16) and q.shape[-1] % 8 == 0
            and q.shape[-1] <= 256 and (q.dtype, q.shape[-1]) not in _flash_unsupported)


def _is_unsupported(err: RuntimeError) -> bool:
    """Whether a flash call's error says the op cannot take these inputs (and
    the fallback should), rather than that the GPU ran out of memory, which
    the fallback, materialising the logits, would only make worse."""
    return not isinstance(err, torch.OutOfMemoryError)


def attention_with_action_lse(q, k, v, *, scale: float, action_rows: tuple[int, int], cond_rows: int):
    """Unmasked attention of one query block, plus the LSE of its action rows.

    Args:
        q: (B', Nh, n_q, d) queries of the block; rows ``action_rows`` are the
            action tokens.
        k, v: (B', Nkv, n_k, d) the keys/values the block sees.
        scale: softmax scale.
        action_rows: ``(start, stop)`` of the action queries within the block.
        cond_rows: B, the conditional-branch rows (the first B of B').

    Returns:
        ``(out (B', Nh, n_q, d), lse float32 (B, Nh, H))``.
    """
    a0, a1 = action_rows
    if _flash_capable(q):
        rep = q.shape[1] // k.shape[1]
        if torch.compiler.is_compiling():  # traced: no try/except; native GQA only once proven eagerly
            return _flash_with_lse(q, *_kv_for_flash(k, v, rep), scale, cond_rows, a0, a1)
        try:
            if rep > 1 and _flash_native_gqa is None:
                out = _try_native_gqa(q, k, v, scale, cond_rows, a0, a1)
                if out is not None:
                    return out
            return _flash_with_lse(q, *_kv_for_flash(k, v, rep), scale, cond_rows, a0, a1)
        except RuntimeError as err:  # e.g. an unsupported head dim on this GPU
            if not _is_unsupported(err):
                raise
            _flash_unsupported.add((q.dtype, q.shape[-1]))
            warnings.warn(f"flash SDPA with log-sum-exp failed for {q.dtype} and head dim {q.shape[-1]} "
                          f"({err}); computing their action-row LSE separately from now on",
                          RuntimeWarning, stacklevel=2)
    out = F.scaled_dot_product_attention(q, k, v, scale=scale, enable_gqa=k.shape[1] != q.shape[1])
    return out, action_logsumexp(q[:cond_rows, :, a0:a1], k[:cond_rows], scale)


class ScoreProfiler:
    """Collects the conditional branch's scores in every layer of one forward.

    Args:
        alpha: (F, G) float32 query weights on the model's device (``None``
            until :meth:`reset` gives them).
        num_layers: L; :meth:`scores` checks that every layer reported.
        cond_rows: B, rows of the conditional branch (the first B rows).
        capture: also keep each layer's ``q_act``, ``k_fut`` and ``lse``
            (tests and diagnostics; costs memory).
        group_bytes: score consecutive layers in one launch, their inputs
            stacked along the batch, until their future keys reach this many
            bytes (``SparseConfig.scoring_group_bytes``); 0: one launch per
            layer. The scores are the same (each batch row is scored on its
            own); the pending layers' tensors stay alive until their launch.
        group_layer_bytes: only layers whose future keys are at most this
            many bytes join a group; a larger one is scored on its own
            (``None``: any size joins).
    """

    def __init__(self, alpha: torch.Tensor | None, num_layers: int, cond_rows: int, *, capture: bool = False,
                 group_bytes: int = 0, group_layer_bytes: int | None = None):
        self.num_layers = num_layers
        self.cond_rows = cond_rows
        self.capture = capture
        self.group_bytes = int(group_bytes)
        self.group_layer_bytes = group_layer_bytes
        self.reset(alpha)

    def reset(self, alpha: torch.Tensor | None) -> None:
        """Starts a new forward: forgets the recorded layers, takes ``alpha``."""
        self.alpha = alpha
        self._scores: dict[int, torch.Tensor] = {}
        self._pending: list[tuple] = []  # (layer, q_act, k_fut, lse, scale) not scored yet
        self.captured: dict[int, dict] = {}

    def record(self, layer: int, q_act: torch.Tensor, k_fut: torch.Tensor, lse: torch.Tensor, scale: float):
        """Scores one layer: q_act (B, Nh, H, d), k_fut (B, Nkv, F*Ns, d), lse (B, Nh, H)."""
        if not 0 <= layer < self.num_layers:
            raise ValueError(f"layer {layer} is outside [0, {self.num_layers}): the adapter's "
                             "AttentionSpec.num_layers must count every attention site")
        if layer in self._scores or any(p[0] == layer for p in self._pending):
            raise RuntimeError(f"layer {layer} profiled twice in one forward: attention sites must have "
                               "distinct layer indices")
        joins = self.group_layer_bytes is None or _bytes(k_fut) <= self.group_layer_bytes
        if self._pending and not (joins and _stackable(self._pending[0], (layer, q_act, k_fut, lse, scale))):
            self._score_pending()
        self._pending.append((layer, q_act, k_fut, lse, scale))
        if not joins or sum(_bytes(p[2]) for p in self._pending) >= self.group_bytes:
            self._score_pending()
        if self.capture:
            self.captured[layer] = dict(q_act=q_act.detach().clone(), k_fut=k_fut.detach().clone(),
                                        lse=lse.detach().clone(), scale=scale)

    def scores(self) -> torch.Tensor:
        """float32 (B, L, F, Ns), layers in order; ends the forward's profile.

        The per-layer maps are released once stacked, so the stack is the only
        copy: a profiler still holding them would keep L maps alive until its
        next forward (the engine reuses one profiler across chunks), and a
        compiled step would return them as extra outputs.
        """
        self._score_pending()
        missing = [i for i in range(self.num_layers) if i not in self._scores]
        if missing:
            raise RuntimeError(f"no attention profile for layers {missing} of {self.num_layers}: the adapter's "
                               "forward must call attention(layer, ...) once for every layer")
        stacked = torch.stack([self._scores[i] for i in range(self.num_layers)], dim=1)
        self._scores = {}
        return stacked

    def _score_pending(self) -> None:
        """One launch for the pending layers (their inputs concatenated along the batch)."""
        if not self._pending:
            return
        layers, q, k, lse, scales = zip(*self._pending)
        self._pending = []
        if len(layers) == 1:
            self._scores[layers[0]] = ops.action_future_scores(q[0], k[0], lse[0], self.alpha, scale=scales[0])
            return
        scores = ops.action_future_scores(torch.cat(q), torch.cat(k), torch.cat(lse), self.alpha, scale=scales[0])
        for layer, s in zip(layers, scores.split(q[0].shape[0])):
            self._scores[layer] = s


def _bytes(t: torch.Tensor) -> int:
    return t.numel() * t.element_size()


def _stackable(a: tuple, b: tuple) -> bool:
    """Whether two pending layers' inputs can share a launch (same shapes, dtypes, devices, scale)."""
    return a[4] == b[4] and all(x.shape == y.shape and x.dtype == y.dtype and x.device == y.device
                                for x, y in zip(a[1:4], b[1:4]))
