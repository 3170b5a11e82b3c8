"""Synthetic, noise-free RGB-D sequences in exact TUM RGB-D layout (``reloc synth``).

A textured room of planar rectangles, seen along a smooth camera path, rendered with
exact depth; deterministic for a seed (the same arguments give byte-identical files).

* :mod:`reloc.synth.scene`: the room's planes (jittered per seed) and their procedural
  textures; ``scene_planes``, ``synthetic_corners_world``, ``make_scene``,
  ``SyntheticScene``.
* :mod:`reloc.synth.render`: per-pixel ray casting of each plane, mip-mapped texture
  sampling, the z-buffer.
* :mod:`reloc.synth.sequence`: the camera path (``camera_poses``) and the writer of a
  sequence folder (``synthesize_sequence``, ``SynthInfo``): PNGs, TUM lists,
  ground truth, camera.yaml; its docstring documents the layout.
"""

from reloc.synth.render import FAR_M, FOCAL_PX, NEAR_M, SynthPlane
from reloc.synth.scene import (
    SyntheticScene,
    make_scene,
    scene_planes,
    synthetic_corners_world,
)
from reloc.synth.sequence import (
    DEPTH_FACTOR,
    DEPTH_TIME_OFFSET_S,
    FRAME_RATE_HZ,
    GT_MARGIN_S,
    GT_RATE_HZ,
    START_TIMESTAMP,
    SynthInfo,
    camera_poses,
    synthesize_sequence,
)

__all__ = [
    "DEPTH_FACTOR",
    "DEPTH_TIME_OFFSET_S",
    "FAR_M",
    "FOCAL_PX",
    "FRAME_RATE_HZ",
    "GT_MARGIN_S",
    "GT_RATE_HZ",
    "NEAR_M",
    "START_TIMESTAMP",
    "SynthInfo",
    "SynthPlane",
    "SyntheticScene",
    "camera_poses",
    "make_scene",
    "scene_planes",
    "synthesize_sequence",
    "synthetic_corners_world",
]
