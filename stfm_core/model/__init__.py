"""The 3DG-STFM / LoFTR network, one step per module."""

from .network import CoarseFeatures, Matches, STFMNet

__all__ = ["CoarseFeatures", "Matches", "STFMNet"]
