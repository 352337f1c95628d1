"""Write an evaluation: results.json (data set -> method -> metric -> value), results.md (tables),
per_pairs.jsonl (every pair's numbers) and run_info.json (command, skipped methods / sets)."""

from __future__ import annotations

import json
import math
from dataclasses import asdict
from pathlib import Path
from typing import Sequence

from stfm_core.evaluation.runner import DatasetOutcome

# (metric key, column header, decimals) per protocol; percentages unless noted.
COLUMNS: dict[str, list[tuple[str, str, int]]] = {
    "pose": [
        ("auc@5", "AUC@5°", 1), ("auc@10", "AUC@10°", 1), ("auc@20", "AUC@20°", 1),
        ("prec@0.0005", "P@5e-4", 1), ("prec@0.0001", "P@1e-4", 1),
        ("correct@0.0005", "#corr@5e-4", 0), ("inliers", "#inliers", 0),
    ],
    "homography": [
        ("auc@3", "AUC@3px", 1), ("auc@5", "AUC@5px", 1), ("auc@10", "AUC@10px", 1),
        ("mma@1", "MMA@1", 1), ("mma@3", "MMA@3", 1), ("mma@5", "MMA@5", 1), ("mma@10", "MMA@10", 1),
        ("mma", "MMA@1-10", 1),
    ],
    "correspondence": [
        ("maa@10", "mAA@10px", 1), ("recall@1", "R@1px", 1), ("recall@3", "R@3px", 1),
        ("recall@5", "R@5px", 1), ("recall@10", "R@10px", 1),
    ],
}
COMMON_COLUMNS = [("matches", "#matches", 0), ("time_ms", "ms/pair", 0), ("searched", "searched", 0),
                  ("failures", "fail", 0)]  # searched: pairs matched in a view of the rotation / scale search
HEADLINE = {"pose": ("auc@5", "auc@10", "auc@20"), "homography": ("auc@3", "auc@5", "auc@10"),
            "correspondence": ("maa@10",)}
HEADLINE_NAME = {"pose": "pose AUC@5/10/20°", "homography": "H AUC@3/5/10px", "correspondence": "mAA@10px"}
NOTES = {
    "pose": "AUC of max(R, t) angular error (essential matrix, RANSAC 0.5 px / mean focal, conf 0.99999); "
            "P@x = share of matches with squared symmetric epipolar distance (normalised) < x.",
    "homography": "Images resized to short side 480; H by RANSAC (3 px) on the 1000 most confident matches; "
                  "AUC of mean corner error; MMA@x = share of matches within x px of the GT warp.",
    "correspondence": "F by MAGSAC (1 px) from the matches; R@x = share of GT correspondences with symmetric "
                      "epipolar distance < x px under that F; mAA = mean of R@1..10.",
}


def _fmt(value: float, decimals: int) -> str:
    if math.isnan(value):
        return "–"
    return f"{value:.{decimals}f}"


def results_dict(outcomes: Sequence[DatasetOutcome]) -> dict[str, dict[str, dict[str, float]]]:
    return {o.dataset: o.summary() for o in outcomes}


def markdown(outcomes: Sequence[DatasetOutcome], command: str) -> str:
    """The Markdown report: an overview table, then one table per data set."""
    methods: list[str] = []
    for o in outcomes:
        methods += [m for m in o.outcomes if m not in methods]
    lines = ["# stfm evaluation", "", f"Command: `{command}`", "", "## Overview", "",
             "Headline metrics per data set and method, in brackets the mean time per pair (the method's "
             "call on the images as loaded, on this machine).", ""]
    lines += ["| data set | pairs | metric | " + " | ".join(methods) + " |", "|---|---|---|" + "---|" * len(methods)]
    for o in outcomes:
        summary = o.summary()
        cells = []
        for m in methods:
            if m in summary:
                cells.append(" / ".join(_fmt(summary[m][k], 1) for k in HEADLINE[o.task])
                             + f" ({_fmt(summary[m]['time_ms'], 0)} ms)")
            else:
                cells.append("skipped" if m in o.outcomes else "–")
        lines.append(f"| {o.dataset} | {o.num_pairs} | {HEADLINE_NAME[o.task]} | " + " | ".join(cells) + " |")
    for o in outcomes:
        summary = o.summary()
        columns = COLUMNS[o.task] + COMMON_COLUMNS
        lines += ["", f"## {o.dataset}: {o.description}", "",
                  f"{o.num_pairs} of {o.total_pairs} pairs. {NOTES[o.task]}", ""]
        lines += ["| method | " + " | ".join(c[1] for c in columns) + " |", "|---|" + "---:|" * len(columns)]
        for label, metrics in summary.items():
            lines.append(f"| {label} | " + " | ".join(_fmt(metrics[k], d) for k, _, d in columns) + " |")
        for label, outcome in o.outcomes.items():
            if outcome.skipped:
                lines.append(f"\n*{label} skipped: {outcome.skipped}.*")
        if o.figures:
            lines.append("")
            lines += [f"![{f.stem}](figures/{f.parent.name}/{f.name})" for f in o.figures]
    return "\n".join(lines) + "\n"


def _jsonable(value: object) -> object:
    if isinstance(value, float) and not math.isfinite(value):
        return None if math.isnan(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    return value


def write_report(out_dir: Path, outcomes: Sequence[DatasetOutcome], command: str, info: dict[str, object]) -> None:
    """(Re)write every report file in ``out_dir`` for the data sets evaluated so far."""
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "results.json").write_text(json.dumps(_jsonable(results_dict(outcomes)), indent=2) + "\n")
    (out_dir / "results.md").write_text(markdown(outcomes, command))
    with open(out_dir / "per_pair.jsonl", "w") as f:
        for o in outcomes:
            for label, outcome in o.outcomes.items():
                for r in outcome.results:
                    f.write(json.dumps(_jsonable({"dataset": o.dataset, "method": label, **asdict(r)})) + "\n")
    skipped = {o.dataset: {m: s.skipped for m, s in o.outcomes.items() if s.skipped} for o in outcomes}
    run_info = {"command": command, **info, "skipped_methods": {k: v for k, v in skipped.items() if v}}
    (out_dir / "run_info.json").write_text(json.dumps(_jsonable(run_info), indent=2) + "\n")
