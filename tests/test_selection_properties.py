"""Property tests of select_tokens: invariants that must hold for any scores,
and agreement between the C++ kernel and the reference."""

import torch
from hypothesis import given, settings, strategies as st

import sparse_wam_rt as swr
from sparse_wam_rt import reference as ref

from test_ops import check_selection_invariants


@st.composite
def selection_problem(draw):
    B = draw(st.integers(1, 3))
    L = draw(st.integers(1, 6))
    F = draw(st.integers(1, 5))
    Ns = draw(st.integers(1, 40))
    anchors = draw(st.integers(0, Ns))
    core = draw(st.integers(0, Ns - anchors))
    k_layer = draw(st.integers(1, 8))
    lam = draw(st.sampled_from([0.0, 0.5, 1.0, 3.0]))
    seed = draw(st.integers(0, 2**31 - 1))
    # Score styles: smooth random, few levels (many exact ties), sparse, corrupted.
    style = draw(st.sampled_from(["random", "levels", "sparse", "corrupt"]))
    g = torch.Generator().manual_seed(seed)
    s = torch.rand(B, L, F, Ns, generator=g)
    if style == "levels":
        s = torch.randint(0, 3, (B, L, F, Ns), generator=g).float() / 4
    elif style == "sparse":
        s = s * (torch.rand(B, L, F, Ns, generator=g) > 0.9)
    elif style == "corrupt":
        specials = torch.tensor([float("nan"), float("inf"), -float("inf"), -1.0, 0.0])
        mask = torch.rand(B, L, F, Ns, generator=g) < 0.2
        s[mask] = specials[torch.randint(0, 5, (int(mask.sum()),), generator=g)]
    return s, core, anchors, k_layer, lam


@settings(max_examples=150, deadline=None)
@given(selection_problem())
def test_selection_invariants_and_reference_agreement(problem):
    scores, core, anchors, k_layer, lam = problem
    sel = swr.select_tokens(scores, core=core, anchors=anchors, informative_layers=k_layer,
                            cv_penalty=lam)
    check_selection_invariants(sel, scores.shape, core, anchors)
    # "levels" scores are multiples of 1/4: sums are exact, ties are exact in
    # both implementations, so agreement must be exact here too.
    assert torch.equal(sel, ref.select_tokens(scores, core=core, anchors=anchors,
                                              informative_layers=k_layer, cv_penalty=lam))
