"""Training and evaluation data: RGB-D pairs with ground-truth geometry.

- ``sample``: RGBDPair (numpy, one pair), PairBatch (torch, a batch), collate_pairs.
- ``synthetic``: SyntheticScenes / SyntheticPairDataset, rendered indoor rooms; TRAIN_SEEDS and the
  held-out VALIDATION_SEEDS.
- ``textures``: procedural textures, photo textures and the mip-mapped atlas the renderer samples.
- ``sequence``: render_sequence, smooth stereo RGB-D camera paths through one synthetic room.
- ``scannet`` / ``megadepth``: readers for the users' data sets in LoFTR's formats.

Only ``sample`` is imported here, so importing the batch types stays cheap; import the other
modules by name.
"""
from stfm_core.data.sample import PairBatch, RGBDPair, collate_pairs

__all__ = ["PairBatch", "RGBDPair", "collate_pairs"]
