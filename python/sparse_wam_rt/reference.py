"""Pure-PyTorch specification of every Pilot op, written to be read.

Each function here is the contract that the C++ (CPU) and CUDA kernels in
``csrc/`` must reproduce; the tests compare every backend against it. Nothing
here is tuned for speed: attention weights are materialised, loops are plain,
and every quantity is named as in ``ALGORITHM.md`` (sections 1-3).

Conventions shared by all implementations
-----------------------------------------
* ``TopK`` returns the indices of the largest keys; equal keys go to the
  smaller index. A NaN key ranks as ``-inf`` (it never beats a number).
* Selection works on *sanitised* scores: an entry that is negative or not
  finite is treated as 0. Scores are attention mass (``>= 0`` by
  construction); the rule keeps a corrupted profile from producing an
  invalid selection and avoids a host-side check (which would need a device
  synchronisation on the GPU).
* Selection arithmetic is float64, and every sum in it runs in a fixed,
  sequential order (``_ordered_sum``): over j within a frame, then over
  frames; over layers in the order given (rank order for the core layers,
  index order for all layers); population std in two passes. Positions with
  identical inputs therefore get bit-identical keys, so the tie rule is exact,
  and the kernels rank like the reference on inputs without near-ties.
  ``layer_quality`` returns float32.
"""

from __future__ import annotations

import math

import torch

from .fields import int_arg

__all__ = [
    "query_weights",
    "action_future_scores",
    "layer_quality",
    "select_tokens",
    "pack_tokens",
    "scatter_merge",
    "scatter_merge_",
    "topk_indices",
    "sanitised_scores",
    "core_score_maps",
]


def query_weights(group_size: int, kind: str = "central") -> torch.Tensor:
    """Query weights ``alpha`` for one frame group of ``group_size`` queries.

    ``"central"``: the outer ``floor(G/4)`` queries on each side weigh 1, the
    others weigh 2, normalised to sum 1 (G=4 -> (1,2,2,1)/6; G<4 -> uniform).
    ``"uniform"``: every query weighs ``1/G``.

    Returns float32 (G,).
    """
    if not isinstance(group_size, int) or isinstance(group_size, bool) or group_size < 1:
        raise ValueError(f"group_size must be a positive int, got {group_size!r}")
    if kind == "uniform":
        w = torch.ones(group_size, dtype=torch.float64)
    elif kind == "central":
        outer = group_size // 4
        w = torch.full((group_size,), 2.0, dtype=torch.float64)
        w[:outer] = 1.0
        w[group_size - outer:] = 1.0
    else:
        raise ValueError(f"kind must be 'central' or 'uniform', got {kind!r}")
    return (w / w.sum()).to(torch.float32)


def _expect(ok: bool, message: str) -> None:
    """The reference's own argument checks: shapes and budgets only (it takes
    any floating dtype, float64 included, for exact comparisons), so that a
    wrong shape is an error here too rather than a silent reshape."""
    if not ok:
        raise ValueError(message)


def action_future_scores(
    q_act: torch.Tensor,
    k_fut: torch.Tensor,
    lse: torch.Tensor,
    alpha: torch.Tensor,
    *,
    scale: float | None = None,
    visible: torch.Tensor | None = None,
) -> torch.Tensor:
    """Frame-aligned action-to-future attention mass of one layer (section 1).

    Args:
        q_act: (B, Nh, H, d) action queries, after q-norm and RoPE.
        k_fut: (B, Nkv, F*Ns, d) future-frame keys, frame-major.
        lse: (B, Nh, H) natural-log log-sum-exp of each action query's scaled
            logits over *all* keys it attends to.
        alpha: (F, G) query weights, G = H // F.
        scale: softmax scale, default ``d ** -0.5``.
        visible: optional bool (H, F*Ns); False keys contribute 0.

    Returns:
        float32 (B, F, Ns): ``S[b,f,j] = 1/Nh sum_h sum_g alpha[f,g] *
        exp(scale <q[b,h,f*G+g], k[b,h//(Nh/Nkv),f*Ns+j]> - lse[b,h,f*G+g])``.
    """
    _expect(q_act.dim() == 4 and k_fut.dim() == 4 and alpha.dim() == 2,
            f"q_act (B, Nh, H, d), k_fut (B, Nkv, F*Ns, d) and alpha (F, G) expected, got shapes "
            f"{tuple(q_act.shape)}, {tuple(k_fut.shape)} and {tuple(alpha.shape)}")
    B, Nh, H, d = q_act.shape
    Nkv, FNs = k_fut.shape[1], k_fut.shape[2]
    F, G = alpha.shape
    _expect(k_fut.shape[0] == B and k_fut.shape[3] == d and Nkv >= 1 and Nh % Nkv == 0,
            f"k_fut must have shape (B={B}, Nkv, F*Ns, d={d}) with Nh={Nh} a multiple of Nkv, "
            f"got {tuple(k_fut.shape)}")
    _expect(F >= 1 and F * G == H and FNs > 0 and FNs % F == 0,
            f"alpha must have shape (F, H/F) with F dividing H={H} and k_fut dim 2 = {FNs}, "
            f"got {tuple(alpha.shape)}")
    # A transposed lse of the same size would otherwise be reshaped silently.
    _expect(tuple(lse.shape) == (B, Nh, H), f"lse must have shape (B, Nh, H) = {(B, Nh, H)}, got {tuple(lse.shape)}")
    _expect(visible is None or tuple(visible.shape) == (H, FNs),
            f"visible must have shape (H, F*Ns) = {(H, FNs)}, got {None if visible is None else tuple(visible.shape)}")
    Ns = FNs // F
    if scale is None:
        scale = d ** -0.5
    q = q_act.float().reshape(B, Nh, F, G, d)
    # GQA: query head h reads kv head h // (Nh // Nkv).
    k = k_fut.float().repeat_interleave(Nh // Nkv, dim=1).reshape(B, Nh, F, Ns, d)
    # Frame f's own query group against frame f's own keys only.
    logits = torch.einsum("bhfgd,bhfnd->bhfgn", q, k) * scale
    prob = torch.exp(logits - lse.float().reshape(B, Nh, F, G, 1))
    if visible is not None:
        blocks = visible.reshape(F, G, F, Ns)
        own = torch.stack([blocks[f, :, f, :] for f in range(F)])  # (F, G, Ns)
        # Hidden keys contribute exactly 0, even where their term is inf or NaN
        # (a product with 0 would turn those into NaN).
        prob = torch.where(own, prob, torch.zeros_like(prob))
    weighted = prob * alpha.float().reshape(1, 1, F, G, 1)
    return weighted.sum(dim=(1, 3)) / Nh


def sanitised_scores(scores: torch.Tensor) -> torch.Tensor:
    """float64 copy of ``scores`` (any shape) with every negative or non-finite
    entry set to 0: the scores that selection, its measures and the heatmaps
    work on (see "Conventions" above)."""
    s = scores.double()
    return torch.where(torch.isfinite(s) & (s > 0), s, torch.zeros_like(s))


def _ordered_sum(x: torch.Tensor, dim: int) -> torch.Tensor:
    """Sum over ``dim`` adding the terms one by one, first to last.

    ``torch.sum`` may add the tail of a row in another order than its body
    (vectorised blocks), which would make equal inputs unequal; a cumulative
    sum on the CPU is strictly sequential.
    """
    return x.cpu().cumsum(dim).select(dim, -1).to(x.device)


def _layer_quality64(scores: torch.Tensor):
    """(R, E, Q) in float64 from sanitised scores (..., L, F, Ns)."""
    s = sanitised_scores(scores)
    F, Ns = s.shape[-2], s.shape[-1]
    mass = _ordered_sum(s, -1)  # (..., F)
    R = _ordered_sum(mass, -1) / F
    sbar = torch.where(mass[..., None] > 0, s / mass[..., None].clamp_min(1e-300), torch.zeros_like(s))
    plogp = torch.where(sbar > 0, sbar * torch.log(sbar.clamp_min(1e-300)), torch.zeros_like(sbar))
    # With Ns == 1 there is a single position: the entropy is 0 by definition.
    norm = F * math.log(Ns) if Ns > 1 else 1.0
    E = -_ordered_sum(plogp.flatten(-2), -1) / norm
    Q = R * (1.0 - E)
    return R, E, Q


def layer_quality(scores: torch.Tensor):
    """Layer quality (section 2) from scores (B, L, F, Ns).

    Returns ``(R, E, Q)``, each float32 (B, L): frame-aligned mass ``R``,
    normalised spatial entropy ``E`` and quality ``Q = R * (1 - E)``.
    """
    return tuple(t.float() for t in _layer_quality64(scores))


def topk_indices(keys: torch.Tensor, k: int) -> torch.Tensor:
    """Indices (last dim) of the ``k`` largest keys, ties to the smaller index.

    NaN ranks as -inf. The result is in rank order (best first).
    """
    keys = torch.nan_to_num(keys.double(), nan=-math.inf)
    order = torch.sort(keys, dim=-1, descending=True, stable=True).indices
    return order[..., :k]


def _weighted_layer_mean(s: torch.Tensor, q: torch.Tensor, layers: torch.Tensor) -> torch.Tensor:
    """sum_l q_l s_l / sum_l q_l over ``layers`` (in that order); the plain mean if sum q_l == 0."""
    s_sel, q_sel = s[layers], q[layers]
    total = _ordered_sum(q_sel, 0)
    if total != 0:
        return _ordered_sum(q_sel[:, None, None] * s_sel, 0) / total
    return _ordered_sum(s_sel, 0) / len(layers)


def _core_map(s: torch.Tensor, q: torch.Tensor, informative_layers: int) -> torch.Tensor:
    """V (F, Ns) of one sample from its sanitised scores s (L, F, Ns) and float64 Q (L,)."""
    return _weighted_layer_mean(s, q, topk_indices(q, min(informative_layers, s.shape[0])))


def core_score_maps(scores: torch.Tensor, informative_layers: int = 6) -> torch.Tensor:
    """V (section 3), the map that each frame's core tokens are ranked by.

    Args:
        scores: (B, L, F, Ns) per-layer scores, any floating dtype and device.
        informative_layers: K_layer >= 1 (all layers where it is >= L).
    Returns:
        float64 (B, F, Ns) on the scores' device: per sample, the Q-weighted
        mean of the sanitised scores over its K_layer layers of largest
        quality (float64 Q, ties to the lower layer; the plain mean where
        their Qs sum to 0), exactly as ``select_tokens`` computes it.
    """
    _expect(scores.dim() == 4, f"scores must have shape (B, L, F, Ns), got {tuple(scores.shape)}")
    informative_layers = int_arg("informative_layers", informative_layers, 1)
    device, scores = scores.device, scores.detach().cpu()
    _, _, Q = _layer_quality64(scores)
    s = sanitised_scores(scores)
    return torch.stack([_core_map(s[b], Q[b], informative_layers) for b in range(s.shape[0])]).to(device)


def select_tokens(
    scores: torch.Tensor,
    *,
    core: int,
    anchors: int,
    informative_layers: int = 6,
    cv_penalty: float = 1.0,
) -> torch.Tensor:
    """Per-frame core tokens plus shared spatial anchors (sections 2-3).

    Args:
        scores: (B, L, F, Ns) per-layer action-to-future scores.
        core: Kc, frame-specific core tokens per frame.
        anchors: Ks, shared anchor positions per frame.
        informative_layers: K_layer, layers (largest quality) used for V.
        cv_penalty: lambda of the anchor key ``mu / (1 + lambda * CV)``.

    Returns:
        int64 (B, F, core + anchors): each frame's kept positions, ascending.
    """
    int_arg("informative_layers", informative_layers, 1)
    _expect(scores.dim() == 4, f"scores must have shape (B, L, F, Ns), got {tuple(scores.shape)}")
    B, L, F, Ns = scores.shape
    _expect(min(core, anchors) >= 0 and informative_layers >= 1 and core + anchors <= Ns,
            f"core >= 0, anchors >= 0, informative_layers >= 1 and core + anchors <= Ns={Ns} expected, "
            f"got core={core}, anchors={anchors}, informative_layers={informative_layers}")
    device, scores = scores.device, scores.detach().cpu()  # a plain per-sample loop: CPU
    _, _, Q_all = _layer_quality64(scores)
    s_all = sanitised_scores(scores)
    out = torch.empty(B, F, core + anchors, dtype=torch.int64)
    for b in range(B):
        s, q = s_all[b], Q_all[b]
        V = _core_map(s, q, informative_layers)  # (F, Ns)
        V_all = _weighted_layer_mean(s, q, torch.arange(L))  # (F, Ns)

        # Common candidate pool, then each frame's core tokens inside it.
        pool = topk_indices(V.max(dim=0).values, Ns - anchors).sort().values
        core_sets = [pool[topk_indices(V[f, pool], core)] for f in range(F)]

        # Shared anchors: strong, consistent positions outside every core set.
        taken = torch.zeros(Ns, dtype=torch.bool)
        for c in core_sets:
            taken[c] = True
        free = torch.nonzero(~taken).flatten()  # ascending, so ties keep index order
        mu = _ordered_sum(V_all, 0) / F
        dev = V_all - mu
        std = torch.sqrt(_ordered_sum(dev * dev, 0) / F)  # population std, two passes
        cv = torch.where(mu > 0, std / mu.clamp_min(1e-300), torch.zeros_like(mu))
        stability = mu / (1.0 + cv_penalty * cv)
        shared = free[topk_indices(stability[free], anchors)]

        for f in range(F):
            out[b, f] = torch.cat([core_sets[f], shared]).sort().values
    return out.to(device)


def pack_tokens(x: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """Rows ``index`` (B, M) of ``x`` (B, N, D) -> (B, M, D), dtype of x."""
    return torch.gather(x, 1, index[..., None].expand(-1, -1, x.shape[-1]))


def scatter_merge(packed: torch.Tensor, cached: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``cached`` (B, N, D) with rows ``index`` (B, M) replaced by ``packed`` (B, M, D).

    Returns a new tensor; ``cached`` is not modified. Indices in a row must be
    distinct.
    """
    return scatter_merge_(packed, cached.clone(), index)


def scatter_merge_(packed: torch.Tensor, cached: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """:func:`scatter_merge` in place: rows ``index`` of ``cached`` become
    ``packed``; returns ``cached``. Indices in a row must be distinct."""
    return cached.scatter_(1, index[..., None].expand(-1, -1, cached.shape[-1]), packed.to(cached.dtype))
