"""Data-set readers by ``--dataset`` name; each states its pose / homography convention."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

from stfm_core.evaluation.readers.base import DatasetError, PairReader, Task
from stfm_core.evaluation.readers.kitti import KittiOdometryReader
from stfm_core.evaluation.readers.multiview import MiddleburyReader, RedwoodReader
from stfm_core.evaluation.readers.planar import EvdReader, HomographySequenceReader, WxbsReader
from stfm_core.evaluation.readers.scannet import ScanNet1500Reader, ScanNetPairsReader
from stfm_core.evaluation.readers.synthetic import SyntheticReader
from stfm_core.evaluation.readers.tum import TumRgbdReader

# Order matters for detection: the first reader whose layout matches a folder reads it.
READERS: dict[str, type[PairReader]] = {
    r.name: r
    for r in (
        ScanNetPairsReader,
        ScanNet1500Reader,
        TumRgbdReader,
        KittiOdometryReader,
        MiddleburyReader,
        RedwoodReader,
        HomographySequenceReader,
        EvdReader,
        WxbsReader,
        SyntheticReader,
    )
}
ALIASES = {"hpatches": "oxford-affine", "kitti-odometry": "kitti", "tum": "tum-rgbd", "scannet1500": "scannet-1500"}


def open_dataset(name: str, root: Optional[Path | str]) -> PairReader:
    """The reader for ``--dataset name`` over ``root``; DatasetError for unknown names or layouts."""
    key = ALIASES.get(name, name)
    if key not in READERS:
        raise DatasetError(f"unknown data set {name!r}; known: {', '.join(sorted([*READERS, *ALIASES]))}")
    reader = READERS[key]
    if root is not None:
        return reader(root)
    if reader is not SyntheticReader:
        raise DatasetError(f"data set {name!r} needs --root")
    return SyntheticReader()  # rendered on the fly: the one reader without a folder


def detect_dataset(root: Path) -> Optional[str]:
    """Name of the first reader whose layout matches ``root``, or None."""
    return next((name for name, reader in READERS.items() if reader.detect(root)), None)


__all__ = ["READERS", "ALIASES", "DatasetError", "PairReader", "Task", "open_dataset", "detect_dataset"]
