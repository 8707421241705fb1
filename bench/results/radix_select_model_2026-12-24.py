"""Python model of warp_select's radix-256 pass logic (csrc/cuda/selection.cuh, 9f189ef),
checked against a sort before the card run of 2026-12-24 (bench/results/cuda_kernels_notes.md,
last section). Run: python3 bench/results/radix_select_model_2026-12-24.py"""
import random
def select(keys, cand, k, fast_end=False):
    """fast_end: results/select_without_tie_scan_2026-12-24.patch's end (no tie scan when every
    matching key is taken), main's since 8194dd6."""
    n = len(keys)
    cs = [keys[i] for i in range(n) if cand[i]]
    cnt = len(cs)
    match = -1
    if k <= 0: mask, prefix, need = 0, 0, 0
    elif k >= cnt: mask, prefix, need = 0, 0, cnt
    else:
        aa = (1<<64)-1; ao = 0
        for u in cs: aa &= u; ao |= u
        hb = -1 if aa == ao else (aa ^ ao).bit_length() - 1
        mask = ((1<<64)-1) if hb < 0 else (((1<<64)-1) & ~((2 << hb) - 1))
        prefix = aa & mask
        need, match = k, cnt
        bit = hb
        while bit >= 0 and match != need:
            lo = max(bit - 7, 0); width = bit - lo + 1; dmask = (1 << width) - 1
            hist = [0]*256
            for u in cs:
                if (u & mask) == prefix: hist[(u >> lo) & dmask] += 1
            acc = 0
            for d in range(255, -1, -1):
                if acc + hist[d] >= need: break
                acc += hist[d]
            need -= acc; match = hist[d]
            prefix |= d << lo; mask |= dmask << lo
            bit = lo - 1
    if fast_end and k > 0 and (k >= cnt or match == need):
        return [bool(cand[i]) and (keys[i] & mask) >= prefix for i in range(n)]
    sel = []
    run = 0
    for i in range(n):
        if not cand[i]: sel.append(False); continue
        u = keys[i] & mask
        if u > prefix: sel.append(True)
        elif u == prefix: sel.append(run < need); run += 1
        else: sel.append(False)
    return sel
random.seed(1)
for trial in range(30000):
    n = random.randint(1, 400)
    mode = random.random()
    if mode < 0.3: keys = [random.getrandbits(64) for _ in range(n)]
    elif mode < 0.6: keys = [random.choice([5, 7, 1<<40, (1<<63)+3]) + random.randint(0, 3) for _ in range(n)]
    else:
        base = random.getrandbits(64) & ~((1<<20)-1)
        keys = [base | random.getrandbits(random.randint(0, 20)) for _ in range(n)]
    cand = [random.random() < 0.8 for _ in range(n)]
    k = random.randint(-1, n + 1)
    sel = select(keys, cand, k, fast_end=trial % 2 == 1)
    order = sorted([i for i in range(n) if cand[i]], key=lambda i: (-keys[i], i))
    want = set(order[:max(k, 0)])
    got = {i for i in range(n) if sel[i]}
    assert got == want, (trial, n, k)
print("ok")
