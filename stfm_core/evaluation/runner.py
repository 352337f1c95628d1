"""Run methods over one data set: load each pair once, match with every method, score with every
estimator, draw the first pair and the recall curves."""

from __future__ import annotations

import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Sequence

import numpy as np
from tqdm import tqdm

from stfm_core.errors import StfmError
from stfm_core.evaluation.estimators import Estimator
from stfm_core.evaluation.methods import Method
from stfm_core.evaluation.plots import draw_matches, draw_recall_curves
from stfm_core.evaluation.protocols import (
    HOMOGRAPHY_AUC_THRESHOLDS_PX,
    POSE_AUC_THRESHOLDS_DEG,
    Matches,
    PairResult,
    protocol_for,
)
from stfm_core.evaluation.readers import PairReader
from stfm_core.evaluation.types import EvalPair

CURVE_THRESHOLDS = {
    "pose": POSE_AUC_THRESHOLDS_DEG,
    "homography": HOMOGRAPHY_AUC_THRESHOLDS_PX,
    "correspondence": (1.0, 5.0, 10.0),
}


@dataclass
class MethodOutcome:
    """All pair results of one method (+ estimator) on one data set, or why it was skipped."""

    label: str
    results: list[PairResult] = field(default_factory=list)
    skipped: Optional[str] = None


@dataclass
class DatasetOutcome:
    dataset: str
    task: str
    description: str
    num_pairs: int  # evaluated (after --max-pairs)
    total_pairs: int  # in the data set
    outcomes: dict[str, MethodOutcome]
    figures: list[Path] = field(default_factory=list)

    def summary(self) -> dict[str, dict[str, float]]:
        """method label -> metric -> value, for the methods that ran."""
        protocol = protocol_for(self.task)
        return {
            label: protocol.summarize(o.results)  # type: ignore[arg-type]
            for label, o in self.outcomes.items()
            if o.skipped is None
        }


def select_pairs(num_pairs: int, max_pairs: Optional[int]) -> list[int]:
    """All indices, or ``max_pairs`` evenly spread over the set (deterministic, first and last kept)."""
    if max_pairs is None or max_pairs >= num_pairs:
        return list(range(num_pairs))
    if max_pairs <= 0:
        return []
    return sorted(set(np.linspace(0, num_pairs - 1, max_pairs).round().astype(int).tolist()))


def method_label(method: Method, estimator: Estimator, estimators: Sequence[Estimator]) -> str:
    if len(estimators) == 1 and estimator.name == "opencv":
        return method.name
    return f"{method.name}+{estimator.name}"


def _safe_name(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9._-]+", "_", text).strip("_")


def run_matcher(method: Method, pair: EvalPair) -> Matches:
    """Match the pair with the method (depth given only to a method that needs it) and time the call."""
    depth0, depth1 = (pair.depth0, pair.depth1) if method.needs_depth else (None, None)
    start = time.perf_counter()
    result = method.matcher.match(pair.image0, pair.image1, depth0, depth1)
    elapsed = time.perf_counter() - start
    return Matches(np.asarray(result.keypoints0, np.float64).reshape(-1, 2),
                   np.asarray(result.keypoints1, np.float64).reshape(-1, 2),
                   np.asarray(result.confidence, np.float64).reshape(-1), elapsed, result.searched is not None)


def run_dataset(
    reader: PairReader,
    methods: Sequence[Method],
    estimators: Sequence[Estimator],
    out_dir: Path,
    max_pairs: Optional[int] = None,
    progress: bool = True,
) -> DatasetOutcome:
    """Evaluate ``methods`` on ``reader``'s pairs; pictures go to ``out_dir/figures/<dataset>/``."""
    protocol = protocol_for(reader.task)
    indices = select_pairs(len(reader), max_pairs)
    outcomes = {
        method_label(m, e, estimators): MethodOutcome(method_label(m, e, estimators))
        for m in methods
        for e in estimators
    }
    figure_dir = out_dir / "figures" / _safe_name(reader.name)
    match_figures: dict[str, Path] = {}
    skipped: dict[str, str] = {}
    for position, index in enumerate(tqdm(indices, desc=reader.name, unit="pair", disable=not progress)):
        pair = protocol.prepare(reader.load(index))
        for method in methods:
            if method.name in skipped:
                continue
            if method.needs_depth and not pair.has_depth:
                skipped[method.name] = f"needs depth; pair {pair.name} has none"
                continue
            try:
                matches = run_matcher(method, pair)
            except StfmError as exc:  # bad input for this method: a failed pair, not a dead run
                print(f"warning: {method.name} failed on {reader.name}/{pair.name}: {exc}", file=sys.stderr)
                matches = Matches.empty()
            for estimator in estimators:
                label = method_label(method, estimator, estimators)
                outcomes[label].results.append(protocol.evaluate(pair, matches, estimator))
            if position == 0:
                errors, threshold, error_name = protocol.match_errors(pair, matches)
                match_figures[method.name] = draw_matches(
                    pair.image0, pair.image1, matches.kpts0, matches.kpts1, errors, threshold,
                    f"{reader.name} / {pair.name} / {method.name}",
                    figure_dir / f"{_safe_name(method.name)}_{_safe_name(pair.name)}.png", error_name,
                )
    for method in methods:
        if method.name in skipped:
            print(f"skipping {method.name} on {reader.name}: {skipped[method.name]}", file=sys.stderr)
            if method.name in match_figures:
                match_figures.pop(method.name).unlink(missing_ok=True)
            for estimator in estimators:
                outcome = outcomes[method_label(method, estimator, estimators)]
                outcome.results.clear()
                outcome.skipped = skipped[method.name]
    figures = list(match_figures.values())
    ran = {label: o for label, o in outcomes.items() if o.skipped is None}
    if ran and indices:
        figures.append(draw_recall_curves(
            {label: protocol.curve_errors(o.results) for label, o in ran.items()},  # type: ignore[arg-type]
            protocol.curve_max, CURVE_THRESHOLDS[reader.task], protocol.curve_label,
            f"{reader.name}: {len(indices)} pairs", figure_dir / "recall_curves.png",
        ))
    return DatasetOutcome(
        dataset=reader.name, task=reader.task, description=reader.description,
        num_pairs=len(indices), total_pairs=len(reader), outcomes=outcomes, figures=figures,
    )


__all__ = ["MethodOutcome", "DatasetOutcome", "run_dataset", "run_matcher", "select_pairs"]
