"""Runs every CUDA kernel of sparse_wam_rt once on small inputs, including the
fallback paths and out-of-range indices, for compute-sanitizer (memcheck,
racecheck): `PYTORCH_NO_CUDA_MEMORY_CACHING=1 compute-sanitizer --tool memcheck
python scripts/sanitize_kernels.py` (without the variable, torch's caching
allocator puts the small tensors inside 2 MiB segments, whose edges are all that
memcheck sees). Prints "sanitize: ok" at the end."""

import argparse
import sys

import torch

import sparse_wam_rt as swr

argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter).parse_args()
if not (torch.cuda.is_available() and swr.cuda_kernels_built()):
    sys.exit("sanitize_kernels: needs a CUDA device and a build with the CUDA kernels "
             f"(CUDA available: {torch.cuda.is_available()}, CUDA kernels built: {swr.cuda_kernels_built()})")
dev = torch.device("cuda")
torch.manual_seed(0)


def scores(dtype, d, Nh=4, Nkv=2, H=8, F=2, Ns=37, vis=True, misalign=False, B=2):
    q = torch.randn(B, Nh, H, d + 1, device=dev).to(dtype)
    k = torch.randn(B, Nkv, F * Ns, d + 1, device=dev).to(dtype)
    q, k = (q[..., 1:], k[..., 1:]) if misalign else (q[..., :d].contiguous(), k[..., :d].contiguous())
    lse = torch.randn(B, Nh, H, device=dev) + 6
    alpha = swr.query_weights(H // F).expand(F, -1).contiguous().to(dev)
    visible = (torch.rand(H, F * Ns, device=dev) > 0.3) if vis else None
    return swr.action_future_scores(q, k, lse, alpha, visible=visible)


for dtype in (torch.bfloat16, torch.float16):
    for d in (64, 72, 128, 256):
        scores(dtype, d)
    scores(dtype, 128, misalign=True)             # element-wise loads
    scores(dtype, 64, Nh=8, Nkv=1, H=8, F=2)      # 32 rows: two row tiles
    scores(dtype, 128, Nh=4, Nkv=4, H=32, F=2, Ns=300, vis=False, B=3)
    scores(dtype, 128, Nh=16, Nkv=8, H=32, F=8, Ns=340, vis=False)  # the Edge shape
    scores(dtype, 128, Nh=40, Nkv=40, H=8, F=2, Ns=150)              # several kv heads per warp
for d in (128, 20):
    scores(torch.float32, d)
scores(torch.float32, 64, misalign=True)

s = torch.rand(2, 5, 3, 37, device=dev)
s[0, 0, 0, :4] = float("nan")
s[1, 2, 1, 3] = -1.0
swr.layer_quality(s)
swr.select_tokens(s, core=5, anchors=7, informative_layers=3)
swr.select_tokens(torch.zeros(2, 3, 2, 20, device=dev), core=4, anchors=6)  # ties everywhere
swr.select_tokens(torch.rand(1, 4, 4, 700, device=dev).half(), core=90, anchors=60)
swr.select_tokens(torch.rand(1, 2, 2, 9, device=dev), core=0, anchors=9)
swr.select_tokens(torch.rand(1, 2, 2, 9, device=dev), core=4, anchors=0)

for D, dtype in ((24, torch.bfloat16), (7, torch.float16), (16, torch.float32)):
    for idt in (torch.int64, torch.int32):
        x = torch.randn(2, 50, D, device=dev).to(dtype)
        idx = torch.stack([torch.randperm(50, device=dev)[:20] for _ in range(2)]).to(idt)
        p = swr.pack_tokens(x, idx)
        swr.scatter_merge(p, x, idx)
        swr.scatter_merge_(p, x.clone(), idx)
        bad = idx.clone()
        # Out of range, and outside the tensors' memory if not skipped: past the
        # last sample's rows and before the first's (an index past one sample's
        # rows would land in the next sample, where memcheck cannot see it).
        bad[-1, 0], bad[0, 3] = 57, -2
        p = torch.ops.sparse_wam_rt.pack_tokens(x, bad)
        torch.ops.sparse_wam_rt.scatter_merge(p, x, bad)
        torch.ops.sparse_wam_rt.scatter_merge_(p, x.clone(), bad)
# The wide copy paths: K = 12 units per lane (D 3072 bf16), multi-segment rows
# (D 4104 bf16, 2052 fp32), and the few-rows regime (K = 4), with bad indices too.
for B, N, M, D, dtype in ((2, 300, 180, 3072, torch.bfloat16), (1, 64, 33, 4104, torch.bfloat16),
                          (1, 40, 17, 2052, torch.float32), (1, 9, 4, 3072, torch.bfloat16)):
    x = torch.randn(B, N, D, device=dev).to(dtype)
    idx = torch.stack([torch.randperm(N, device=dev)[:M] for _ in range(B)])
    p = swr.pack_tokens(x, idx)
    swr.scatter_merge(p, x, idx)
    swr.scatter_merge_(p, x.clone(), idx)
    bad = idx.clone()
    bad[-1, 0], bad[0, -1] = N + 5, -1  # past the last sample's rows, before the first's
    p = torch.ops.sparse_wam_rt.pack_tokens(x, bad)
    torch.ops.sparse_wam_rt.scatter_merge(p, x, bad)
    torch.ops.sparse_wam_rt.scatter_merge_(p, x.clone(), bad)
# select_tokens at the paper's Edge shape, with 16 frames in bf16,
swr.select_tokens(torch.rand(2, 28, 8, 340, device=dev), core=80, anchors=104, informative_layers=6)
swr.select_tokens(torch.rand(1, 6, 16, 97, device=dev).bfloat16(), core=20, anchors=30, informative_layers=4)
# ... and past the shared-memory staging limits (keys read from global memory).
swr.select_tokens(torch.rand(1, 3, 16, 10000, device=dev), core=900, anchors=1100)
swr.select_tokens(torch.rand(1, 2, 2, 14000, device=dev), core=500, anchors=700)
swr.select_tokens(torch.rand(1, 2, 1, 30000, device=dev), core=900, anchors=700)
x = torch.randn(3, 40, 66, device=dev).to(torch.bfloat16)[..., 1:65].transpose(0, 1).contiguous().transpose(0, 1)
idx = torch.randint(0, 40, (3, 11), device=dev)
swr.pack_tokens(x, idx)
# The in-place merge into a cache whose rows are not contiguous (written through a copy).
cache = torch.randn(3, 40, 8, device=dev).transpose(1, 2).contiguous().transpose(1, 2)
idx = torch.stack([torch.randperm(40, device=dev)[:11] for _ in range(3)])
swr.scatter_merge_(torch.randn(3, 11, 8, device=dev), cache, idx)
torch.cuda.synchronize()
print("sanitize: ok")
