"""Input factories, output poisoning and a PNG reader shared by the tests."""

import math
import struct
import zlib

import torch


def poison_allocator(nbytes, device="cuda"):
    """Leave a freed block of 0xFF bytes in the CUDA caching allocator, so that
    the next outputs of about that size in all are likely carved from it: an
    element a kernel forgets to write then reads as NaN (float) or -1 (int).
    On the CPU it does nothing: the ops' outputs come from malloc, which no
    test can poison from Python (the CUDA runs of the same tests do).
    """
    if torch.device(device).type != "cuda":
        return
    t = torch.full((max(int(nbytes), 512),), -1, dtype=torch.int8, device=device)
    del t


def poison_for_outputs(device, *numels_bytes):
    """:func:`poison_allocator` for several outputs, each rounded up to the
    allocator's 512-byte blocks (one freed block they can all be carved from)."""
    poison_allocator(sum(512 * math.ceil(max(n, 1) / 512) for n in numels_bytes), device)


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
    # A different weight for every (frame, query): a kernel that read alpha[g]
    # or alpha[0, g] instead of alpha[f, g] must fail. Rows sum to 1 as the
    # engine's do (query_weights' values are tested on their own).
    w = torch.rand(F, H // F, generator=gen) + 0.25
    alpha = w / w.sum(dim=1, keepdim=True)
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


def read_png(path):
    """uint8 (H, W, 3) pixels of an 8-bit RGB, unfiltered PNG (what
    ``heatmap.write_png`` writes), after checking its signature, every
    chunk's CRC, the header and the image data's size."""
    data = open(path, "rb").read()
    assert data[:8] == b"\x89PNG\r\n\x1a\n"
    pos, chunks = 8, {}
    while pos < len(data):
        (n,) = struct.unpack(">I", data[pos:pos + 4])
        kind, body = data[pos + 4:pos + 8], data[pos + 8:pos + 8 + n]
        (crc,) = struct.unpack(">I", data[pos + 8 + n:pos + 12 + n])
        assert crc == zlib.crc32(kind + body) & 0xFFFFFFFF, kind
        chunks[kind] = chunks.get(kind, b"") + body
        pos += 12 + n
    w, h, depth, colour, compression, filtering, interlace = struct.unpack(">IIBBBBB", chunks[b"IHDR"])
    assert (depth, colour, compression, filtering, interlace) == (8, 2, 0, 0, 0) and chunks[b"IEND"] == b""
    raw = torch.frombuffer(bytearray(zlib.decompress(chunks[b"IDAT"])), dtype=torch.uint8)
    assert raw.numel() == h * (1 + 3 * w)
    rows = raw.view(h, 1 + 3 * w)
    assert bool((rows[:, 0] == 0).all()), "every row unfiltered"
    return rows[:, 1:].reshape(h, w, 3).clone()
