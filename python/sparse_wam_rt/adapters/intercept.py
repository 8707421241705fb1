"""Route a model's own ``scaled_dot_product_attention`` calls to the engine.

Most DiT code computes q, k, v inside an attention module (after q/k norms and
rotary embedding) and then calls ``torch.nn.functional.scaled_dot_product_attention``.
:func:`route_sdpa` turns such modules into attention sites without editing
them: while the context is active, an SDPA call made *inside* ``sites[i]``
goes to ``attention(i, q, k, v, scale=...)`` instead; SDPA calls elsewhere
(cross-attention modules, other code) run unchanged.

It uses a ``TorchFunctionMode`` (PyTorch's supported interception point) and
module forward hooks that mark which site is running; both are removed on
exit.
"""

from __future__ import annotations

import contextlib
from typing import Sequence

import torch
import torch.nn.functional as F
from torch.overrides import TorchFunctionMode

from .base import AttentionFn

__all__ = ["route_sdpa"]


class _SdpaRouter(TorchFunctionMode):
    def __init__(self, attention: AttentionFn):
        super().__init__()
        self.attention = attention
        self.active: int | None = None
        self.calls = 0

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func is not F.scaled_dot_product_attention or self.active is None:
            return func(*args, **kwargs)
        names = ("query", "key", "value", "attn_mask", "dropout_p", "is_causal", "scale", "enable_gqa")
        bound = dict(zip(names, args))
        bound.update(kwargs)
        if bound.get("dropout_p", 0.0) not in (0, 0.0):
            raise ValueError(f"attention site {self.active}: dropout_p must be 0 at inference, "
                             f"got {bound['dropout_p']}")
        if bound.get("is_causal", False):
            raise ValueError(f"attention site {self.active}: is_causal=True is not a layout visibility; "
                             "describe the visibility in the adapter's TokenLayout instead")
        if self.calls:
            raise RuntimeError(f"attention site {self.active} called scaled_dot_product_attention more "
                               "than once; list the module that makes exactly one joint call per layer")
        self.calls += 1
        # The layout's visibility replaces the model's own attn_mask.
        return self.attention(self.active, bound["query"], bound["key"], bound["value"],
                              scale=bound.get("scale"))


@contextlib.contextmanager
def route_sdpa(sites: Sequence[torch.nn.Module], attention: AttentionFn):
    """Context manager: SDPA calls inside ``sites[i]`` go to ``attention(i, ...)``.

    Args:
        sites: one module per layer, each making exactly one joint-attention
            SDPA call per forward (layer ``i`` = ``sites[i]``).
        attention: the engine's attention function,
            ``attention(layer, q, k, v, scale=None) -> (B, Nh, N, d)``.

    The model's ``attn_mask`` argument at those calls is ignored: the engine
    applies the visibility the adapter declared in its ``TokenLayout``
    (tests compare the two). ``is_causal=True`` and dropout are refused.
    """
    router = _SdpaRouter(attention)
    handles = []

    def enter(index):
        def hook(module, args, kwargs=None):
            router.active, router.calls = index, 0
        return hook

    def leave(index):
        def hook(module, args, output, kwargs=None):
            if router.calls != 1:
                raise RuntimeError(f"attention site {index} ({type(module).__name__}) made {router.calls} "
                                   "scaled_dot_product_attention calls, expected exactly 1")
            router.active = None
        return hook

    try:
        for i, site in enumerate(sites):
            handles.append(site.register_forward_pre_hook(enter(i)))
            handles.append(site.register_forward_hook(leave(i)))
        with router:
            yield router
    finally:
        for h in handles:
            h.remove()
