"""One-off A/B timing of the CPU scoring kernel against the PyTorch reference
(2026-12-17, fifth session): paper shapes, bf16, contiguous and (B, L, heads, d)
strided q/k, perf_counter median of 7 calls. Run once per build:
`.venv/bin/python bench/results/cpu_scores_ab_2026-12-17.py`."""
import torch, time, statistics, sparse_wam_rt as swr
from sparse_wam_rt import reference as ref
torch.manual_seed(0)
def inputs(B,Nh,Nkv,F,Ns,H=32,d=128,dtype=torch.bfloat16, strided=False):
    q=torch.randn(B,Nh,H,d).to(dtype); k=torch.randn(B,Nkv,F*Ns,d).to(dtype)
    if strided:
        q=q.transpose(1,2).contiguous().transpose(1,2); k=k.transpose(1,2).contiguous().transpose(1,2)
    lse=torch.randn(B,Nh,H).abs()+8; alpha=swr.query_weights(H//F).expand(F,-1).contiguous()
    return q,k,lse,alpha
def t(fn,n=7):
    fn(); ts=[]
    for _ in range(n):
        t0=time.perf_counter(); fn(); ts.append(time.perf_counter()-t0)
    return 1e3*statistics.median(ts)
for name,(B,Nh,Nkv,F,Ns) in dict(edge=(2,16,8,8,340),nano=(2,32,8,8,360),fastwam=(1,24,24,2,98)).items():
  for strided in (False,True):
    a=inputs(B,Nh,Nkv,F,Ns,strided=strided)
    r=t(lambda: ref.action_future_scores(*a)); k=t(lambda: swr.action_future_scores(*a))
    err=(swr.action_future_scores(*a)-ref.action_future_scores(*a)).abs().max().item()
    print(f"{name:8s} strided={strided!s:5s} ref {r:7.2f} ms  kernel {k:7.2f} ms  {r/k:5.2f}x  maxerr {err:.2e}")
