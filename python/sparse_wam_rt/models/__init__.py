"""Reference world action models.

* :class:`JointWAM` / :class:`WAMConfig` / :class:`WAMInputs`: the joint
  video-action diffusion transformer (MoT, GQA, block masks, 3D/1D RoPE,
  per-token modulation, q/k norm, text cross-attention or prefix).
* presets: ``fastwam-joint``, ``cosmos3-edge``, ``cosmos3-nano``, ``tiny``
  (:func:`get_preset`, :func:`build_model`, :func:`scaled_down`,
  :func:`example_inputs`).
* FLOP counts: :func:`forward_flops`, :func:`chunk_flops`.
* :class:`TwinTowerWAM`: an independently written WAM, the example for
  bringing your own model through an adapter.
"""

from .wam import JointWAM, WAMConfig, WAMContext, WAMInputs
from .presets import PRESETS, build_model, example_inputs, get_preset, preset_names, scaled_down
from .flops import FlopCount, attention_pairs, chunk_flops, forward_flops, prepare_flops, scoring_flops
from .twin_tower import TwinTowerConfig, TwinTowerWAM

__all__ = ["JointWAM", "WAMConfig", "WAMContext", "WAMInputs", "PRESETS", "build_model", "example_inputs",
           "get_preset", "preset_names", "scaled_down", "FlopCount", "attention_pairs", "chunk_flops",
           "forward_flops", "prepare_flops", "scoring_flops", "TwinTowerConfig", "TwinTowerWAM"]
