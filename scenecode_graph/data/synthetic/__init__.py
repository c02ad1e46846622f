"""A SceneNet-like synthetic indoor world: furnished rooms, camera walks, rendered frames.

    from scenecode_graph.data.synthetic import SyntheticSequence, make_room, render_frame
    seq = SyntheticSequence(seed=0, num_frames=50, width=256, height=192, baseline="default")
    frame = seq[12]                          # Frame: rgb, depth, labels, instances, pose, camera
    other = render_frame(seq.room, pose, seq.camera)   # any other view of the same room

* ``make_room(seed)`` (scene.py): a procedural room (walls, floor, ceiling, windows, paintings,
  rugs) furnished with box-built objects of all 13 NYUv2 classes, with procedural textures whose
  families are shared between classes on purpose (textures.py).
* ``render_frame`` (render.py): vectorised ray casting; depth is z in metres (valid everywhere in a
  closed room), Lambertian shading from fixed lights, so colours do not depend on the viewpoint.
* ``make_trajectory`` (trajectory.py): smooth walks whose consecutive-frame motion matches
  SceneNet RGB-D (rotation mean 5.95 deg, translation mean 0.149 m) for baseline="default";
  "small" and "large" scale both by 0.4 and 2.0.

Seed convention (train vs test): scene seeds 0 .. 999_999 are training scenes; seeds
>= HOLD_OUT_SEED = 1_000_000 are the held-out test scenes.
``SyntheticSequence(seed, hold_out=True)`` is the same as ``SyntheticSequence(seed + 1_000_000)``
for seed < 1_000_000, and ``held_out_seed(i)`` is the seed of the i-th held-out scene.
Everything is deterministic per seed: the same seed gives identical arrays.
"""
from .render import render_frame
from .scene import Room, make_room
from .sequence import DEFAULT_HFOV_DEG, HOLD_OUT_SEED, SyntheticSequence, held_out_seed
from .trajectory import BASELINES, ROT_MEAN_DEG, TRANS_MEAN, make_trajectory

__all__ = ["SyntheticSequence", "make_room", "render_frame", "make_trajectory", "Room",
           "HOLD_OUT_SEED", "held_out_seed", "DEFAULT_HFOV_DEG", "BASELINES", "TRANS_MEAN",
           "ROT_MEAN_DEG"]
