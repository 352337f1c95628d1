"""The 3DG-STFM / LoFTR network, one step per module."""

from .network import CoarseFeatures, NetworkMatches, STFMNet

__all__ = ["CoarseFeatures", "NetworkMatches", "STFMNet"]
