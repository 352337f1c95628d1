"""Make a run's model.pt the embedded student (or, with --dest, teacher), keeping the provenance of every
training stage.

    python -m stfm_core.training.promote runs/ft640v2/model.pt [--dest stfm_core/weights/student_lite.pt]
    python -m stfm_core.training.promote runs/teacher/model.pt --dest stfm_core/weights/teacher_lite.pt

A fine-tune's meta counts only its own steps; the weights it started from were trained before. The
embedded file's meta therefore gets `history`: the meta of every earlier stage (oldest first), and
`cumulative`: steps, pairs and hours summed over all stages. Only for checkpoints chosen on the
held-out synthetic validation (never on ../shared/data).
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Optional

from .. import checkpoints

EMBEDDED_STUDENT = Path(__file__).resolve().parents[1] / "weights" / "student_lite.pt"


def promote(source: Path, dest: Path = EMBEDDED_STUDENT) -> dict:
    """Write `source`'s weights to `dest` with the history of the stages it descends from; returns the meta.

    The stages are followed through each meta's `init`. A file that carries its own `history` (an embedded
    one: `dest` itself for a fine-tune of the embedded weights, or the embedded student a teacher was made
    from) ends the walk with that history. Where the walk ends at a file that no longer exists (`runs/` may be
    gone), `dest`'s current history is taken as the earlier past, as a fine-tune of `dest` would have it."""
    new = checkpoints.read_file(source)
    meta = dict(new["meta"])
    between: list[dict] = []
    earlier: Optional[list[dict]] = None
    init = meta.get("init")
    while init and Path(init).exists() and len(between) < 20:
        stage = dict(checkpoints.read_file(init)["meta"])
        stage.pop("cumulative", None)
        embedded = "history" in stage or Path(init).resolve() == dest.resolve()
        its_past = list(stage.pop("history", []))
        between.insert(0, stage)
        if embedded:
            earlier = its_past
            break
        init = stage.get("init")
    if earlier is None:
        old_meta = dict(checkpoints.read_file(dest)["meta"]) if dest.exists() else {}
        earlier = list(old_meta.pop("history", []))
        old_meta.pop("cumulative", None)
        if old_meta:
            earlier.append(old_meta)
    history = earlier + between
    stages = history + [meta]
    meta["history"] = history
    meta["cumulative"] = {"stages": len(stages),
                          "steps": sum(int(s.get("steps", 0)) for s in stages),
                          "pairs_seen": sum(int(s.get("pairs_seen", 0)) for s in stages),
                          "hours": round(sum(float(s.get("wall_time_s", 0.0)) for s in stages) / 3600, 2)}
    loaded = checkpoints.load_checkpoint(source)
    checkpoints.save_model(dest, loaded.state_dict, loaded.config, meta)
    return meta


def main(argv: Optional[list[str]] = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m stfm_core.training.promote", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("source", type=Path, help="a run's model.pt")
    parser.add_argument("--dest", type=Path, default=EMBEDDED_STUDENT)
    args = parser.parse_args(argv)
    meta = promote(args.source, args.dest)
    print(f"wrote {args.dest}: {meta['cumulative']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
