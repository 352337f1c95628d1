"""Training and evaluation data: RGB-D pairs with ground-truth geometry.

- ``sample``: RGBDPair (numpy, one pair), PairBatch (torch, a batch), collate_pairs.
- ``synthetic``: SyntheticScenes / SyntheticPairDataset, rendered indoor rooms; TRAIN_SEEDS and the
  held-out VALIDATION_SEEDS; camera pair sampling.
- ``synthetic_scene``: SyntheticConfig, the room-with-furniture scene description and sample_scene.
- ``synthetic_render``: ray casting, shading, and the camera and depth sensor models of those scenes.
- ``textures``: procedural textures, photo textures and the mip-mapped atlas the renderer samples.
- ``sequence``: render_sequence, smooth stereo RGB-D camera paths through one synthetic room (render_orbit:
  its left camera alone); render_drive, one camera driving down a street or walking a corridor (the
  promotion suite's clips are orbits and drives).
- ``photo_planes``: a training photo on a plane seen twice (mild, or wide: scale 0.5-2x, rotation, tilt).
- ``street``: KITTI-like streets and corridors with forward camera motion, exact depth to 80 m.
- ``appearance``: day/night, colour transfer, shading, blur and noise between the two views.
- ``mixture``: TrainingMixture, which family renders the pair of a seed (data mixes v1, v2, v1+v2).
- ``scannet`` / ``megadepth``: readers for the users' data sets in LoFTR's formats.

Only ``sample`` is imported here, so importing the batch types stays cheap; import the other
modules by name.
"""
from stfm_core.data.sample import PairBatch, RGBDPair, collate_pairs

__all__ = ["PairBatch", "RGBDPair", "collate_pairs"]
