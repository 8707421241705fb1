"""Input factories shared by the op tests."""

import torch

import sparse_wam_rt as swr


def scoring_inputs(gen, *, B=2, Nh=4, Nkv=2, H=8, d=72, F=4, Ns=97, obs=13, dtype=torch.float32,
                   with_visible=False):
    """Random q/k plus an lse computed (in float64) over obs + future + action
    keys, so that the mass of future keys is < 1 as in a real layer.

    Returns dict(q_act, k_fut, lse, alpha, visible, k_all, q64, vis_all) on CPU.
    """
    q = torch.randn(B, Nh, H, d, generator=gen).to(dtype)
    k_obs = torch.randn(B, Nkv, obs, d, generator=gen).to(dtype)
    k_fut = torch.randn(B, Nkv, F * Ns, d, generator=gen).to(dtype)
    k_act = torch.randn(B, Nkv, H, d, generator=gen).to(dtype)
    k_all = torch.cat([k_obs, k_fut, k_act], dim=2)
    visible = (torch.rand(H, F * Ns, generator=gen) > 0.3) if with_visible else None
    vis_all = torch.ones(H, k_all.shape[2], dtype=torch.bool)
    if visible is not None:
        vis_all[:, obs:obs + F * Ns] = visible
    logits = torch.einsum("bhqd,bhkd->bhqk", q.double(),
                          k_all.double().repeat_interleave(Nh // Nkv, dim=1)) * d ** -0.5
    logits = logits.masked_fill(~vis_all, float("-inf"))
    lse = torch.logsumexp(logits, dim=-1).float()
    alpha = swr.query_weights(H // F).expand(F, -1).contiguous()
    return dict(q_act=q, k_fut=k_fut, lse=lse, alpha=alpha, visible=visible, logits=logits, obs=obs,
                F=F, Ns=Ns)


def materialised_scores64(inp):
    """Section-1 scores from the full float64 softmax: the independent oracle."""
    probs = torch.softmax(inp["logits"], dim=-1)  # (B, Nh, H, all keys)
    F, Ns, obs = inp["F"], inp["Ns"], inp["obs"]
    B, Nh, H, _ = probs.shape
    G = H // F
    fut = probs[..., obs:obs + F * Ns].reshape(B, Nh, F, G, F, Ns)
    own = torch.stack([fut[:, :, f, :, f, :] for f in range(F)], dim=2)  # (B, Nh, F, G, Ns)
    alpha = inp["alpha"].double().reshape(1, 1, F, G, 1)
    return (own * alpha).sum(dim=(1, 3)) / Nh


def to(inp, device):
    return {k: (v.to(device) if isinstance(v, torch.Tensor) else v) for k, v in inp.items()}
