"""Route a model's own ``scaled_dot_product_attention`` calls to the engine.

Most DiT code computes q, k, v inside an attention module (after q/k norms and
rotary embedding) and then calls ``torch.nn.functional.scaled_dot_product_attention``.
:class:`SdpaRouter` turns such modules into attention sites without editing
them: inside ``router.route(attention)``, an SDPA call made *inside*
``sites[i]`` goes to ``attention(i, q, k, v, scale=...)`` instead; SDPA calls
elsewhere (cross-attention modules, other code) run unchanged.

It is a ``TorchFunctionMode`` (PyTorch's supported interception point) plus
forward hooks on the sites that mark which site is running. The hooks are
registered once, when the router is built, and do nothing outside ``route``:
registering hooks is not something ``torch.compile(fullgraph=True)`` can trace,
while calling modules that carry hooks and entering a mode are, so a step that
routes through a router compiles whole.
"""

from __future__ import annotations

import contextlib
import weakref
from typing import Iterator, Sequence

import torch
import torch.nn.functional as F
from torch.overrides import TorchFunctionMode

from .base import AttentionFn

__all__ = ["SdpaRouter"]

# Tensor methods written in Python (torch/_tensor.py) end in ``super().<name>()``,
# which Dynamo cannot trace when a TorchFunctionMode hands it the Python method
# (pytorch/pytorch#179853, still so in 2.13). Under torch.compile the router
# calls the C function these wrap instead; eager calls are passed on as they came.
# Pairs scanned by identity, not a dict: Dynamo did not match the traced method
# as a dict key (the lookup missed and the graph broke).
_COMPILABLE_EQUIVALENT = ((torch.Tensor.unflatten, torch.unflatten),)

_SDPA_ARGS = ("query", "key", "value", "attn_mask", "dropout_p", "is_causal", "scale", "enable_gqa")


class SdpaRouter(TorchFunctionMode):
    """Sends the SDPA call inside ``sites[i]`` to an attention function.

    Args:
        sites: one module per layer, each making exactly one joint-attention
            SDPA call per forward (layer ``i`` = ``sites[i]``). Each gets a
            forward pre-hook and a forward hook, inert outside :meth:`route`
            (:meth:`remove` takes them off).
        owner: optional object (say, the adapter that builds the router) whose
            garbage collection calls :meth:`remove`. The hooks hold the router,
            not the owner, so an owner that is dropped does not leave them on
            the model.

    The model's ``attn_mask`` at those calls is not applied: the engine
    applies the visibility the adapter declared in its ``TokenLayout``. The
    mask is passed on to the attention function as ``attn_mask``, which the
    engine's checks against that visibility (a float mask, which may carry a
    bias, is refused). A call without ``scale`` gets ``q.shape[-1] ** -0.5``,
    what SDPA itself would use. ``is_causal=True`` and dropout are refused.
    """

    def __init__(self, sites: Sequence[torch.nn.Module], owner: object | None = None):
        super().__init__()
        if not sites:
            raise ValueError("sites: expected at least one attention module, got none")
        self.attention: AttentionFn | None = None  # set only inside route()
        self.active: int | None = None             # the site whose forward is running
        self.calls = 0                             # SDPA calls made by that site so far
        self._handles = []
        self.hooked = True  # a plain flag, not the handles: Dynamo traces route() and cannot read those
        for i, site in enumerate(sites):
            self._handles.append(site.register_forward_pre_hook(self._entering(i)))
            self._handles.append(site.register_forward_hook(self._leaving(i)))
        if owner is not None:
            weakref.finalize(owner, self.remove)

    def _entering(self, index: int):
        def hook(module, args):
            if self.attention is not None:
                self.active, self.calls = index, 0
        return hook

    def _leaving(self, index: int):
        def hook(module, args, output):
            if self.attention is None:
                return
            if self.calls != 1:
                raise RuntimeError(f"attention site {index} ({type(module).__name__}) made {self.calls} "
                                   "scaled_dot_product_attention calls, expected exactly 1")
            self.active = None
        return hook

    @contextlib.contextmanager
    def route(self, attention: AttentionFn) -> Iterator["SdpaRouter"]:
        """Context manager: SDPA calls inside ``sites[i]`` go to ``attention(i, ...)``.

        Args:
            attention: the engine's attention function,
                ``attention(layer, q, k, v, scale=None) -> (B, Nh, Nq, d)``.
        """
        if self.attention is not None:
            raise RuntimeError("SdpaRouter.route is already active: routes do not nest")
        if not self.hooked:  # without its hooks no call would reach `attention`: refuse, not pass through
            raise RuntimeError("SdpaRouter.route after remove(): the router's hooks are off its sites")
        self.attention, self.active, self.calls = attention, None, 0
        try:
            with self:
                yield self
        finally:
            self.attention, self.active = None, None

    def remove(self) -> None:
        """Take the router's hooks off its sites; :meth:`route` refuses from then on."""
        for handle in self._handles:
            handle.remove()
        self._handles = []
        self.hooked = False

    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        if func is not F.scaled_dot_product_attention or self.active is None:
            if torch.compiler.is_compiling():
                for python_method, c_function in _COMPILABLE_EQUIVALENT:
                    if func is python_method:
                        func = c_function
            return func(*args, **kwargs)
        bound = dict(zip(_SDPA_ARGS, args))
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
        q = bound["query"]
        scale = bound.get("scale")
        if scale is None:  # SDPA's own default, not the adapter's AttentionSpec.scale
            scale = q.shape[-1] ** -0.5
        mask = bound.get("attn_mask")
        # The layout's visibility replaces the model's own attn_mask; the engine checks that they agree.
        extra = {} if mask is None else {"attn_mask": mask}
        return self.attention(self.active, q, bound["key"], bound["value"], scale=scale, **extra)
