"""The project's synthetic held-out split (rendered RGB-D pairs, exact GT).

Pose convention: ``RGBDPair.T_0to1`` maps camera-0 to camera-1 coordinates (X1 = R X0 + t),
the project-wide contract. Pairs: ``SyntheticPairDataset`` over ``VALIDATION_SEEDS`` in order
(320x240). ``--root``, when given, is the texture folder of the renderer (default: procedural
textures only). ``stfm_core.data.synthetic`` is imported only when this reader is used.
"""

from __future__ import annotations

from pathlib import Path
from typing import Optional

from stfm_core.evaluation.readers.base import DatasetError, PairReader
from stfm_core.evaluation.types import EvalPair, PoseGT


class SyntheticReader(PairReader):
    """Held-out synthetic pairs, rendered on demand."""

    name = "synthetic"
    task = "pose"
    description = "synthetic held-out split (rendered RGB-D, 320x240)"

    def __init__(self, root: Optional[Path | str] = None) -> None:
        if root is not None:
            super().__init__(root)
        try:
            from stfm_core.data.synthetic import VALIDATION_SEEDS, SyntheticPairDataset
        except ImportError as exc:
            raise DatasetError(f"synthetic: stfm_core.data.synthetic is not available ({exc})") from exc
        self.root = Path(root) if root is not None else Path(".")
        self._seeds = list(VALIDATION_SEEDS)
        self._dataset = SyntheticPairDataset(self._seeds, texture_dir=Path(root) if root is not None else None)
        self.pair_names = [f"synthetic_{seed}" for seed in self._seeds]
        self._require_pairs()

    @classmethod
    def detect(cls, root: Path) -> bool:
        return False  # generated, never found on disk

    def load(self, index: int) -> EvalPair:
        pair = self._dataset[index]
        return EvalPair(
            name=self.pair_names[index], image0=pair.image0, image1=pair.image1,
            gt=PoseGT(pair.K0, pair.K1, pair.T_0to1), depth0=pair.depth0, depth1=pair.depth1,
        )
