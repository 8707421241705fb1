"""How a WAM describes itself to the Pilot engine.

* :class:`TokenLayout` / :class:`Segment`: the joint sequence's segments,
  F, Ns, H and the visibility rule.
* :class:`WAMAdapter`: the protocol (layout, attention geometry, ``prepare``
  once per chunk, ``forward`` per step with the engine's attention function).
* :class:`SdpaRouter`: turns a model's own
  ``scaled_dot_product_attention`` calls into attention sites, no edit needed.
* :class:`JointWAMAdapter`: the adapter of the reference model;
  :class:`TwinTowerAdapter`: the bring-your-own-WAM example.
"""

from .base import AttentionFn, AttentionSpec, TokenContext, TokenTensor, WAMAdapter
from .intercept import SdpaRouter
from .joint_wam import JointWAMAdapter
from .layout import Segment, TokenLayout
from .twin_tower import TwinTowerAdapter

__all__ = ["AttentionFn", "AttentionSpec", "TokenContext", "TokenTensor", "WAMAdapter", "SdpaRouter",
           "Segment", "TokenLayout", "JointWAMAdapter", "TwinTowerAdapter"]
