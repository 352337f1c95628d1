#!/usr/bin/env python3
"""The lite student's backbone in PyTorch, ONNX Runtime and OpenVINO on this CPU, in one run (issue 11).

Measurement only: neither runtime is a dependency of the project (install them into the venv to run this:
`.venv/bin/pip install onnxruntime==1.32.0 onnx==1.23.2 openvino==2026.5.0`).

Rows, on the Middlebury pair the model benchmark uses (scaled to 640x480, both images in one batch as
`STFMNet.encode` runs them):
  * the backbone's bottom-up half (`ResNetFPN.bottom_up`: the coarse map and the pyramid the fine maps
    start from) and its dense top-down half (`ResNetFPN.top_down`), each in PyTorch eager (channels_last,
    the Matcher's layout), ONNX Runtime (CPU provider, graph optimisations on) and OpenVINO (CPU, f32
    inference precision), interleaved, median ms of --repeats after a warm-up, with the largest absolute
    difference of each output from PyTorch's;
  * with --match: `Matcher.match` end to end with the bottom-up half in each backend, its time and
    whether its matches are those of PyTorch (same cells, keypoints within 1e-3 px, confidences within 1e-4).
A backend that is not installed is left out of the rows.

    .venv/bin/python scripts/bench_backends.py [--threads 1,2] [--repeats 5] [--match]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
import warnings
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import Tensor, nn

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_model import interleaved, load_pair  # noqa: E402  (a script beside this one, not a package)

from stfm_core import Matcher, MatchResult  # noqa: E402
from stfm_core.model.backbone import Pyramid, ResNetFPN  # noqa: E402
from stfm_core.preprocess import normalise_images, prepare  # noqa: E402

Run = Callable[..., list[np.ndarray]]  # inputs (contiguous float32 arrays) -> outputs as numpy


class BottomUp(nn.Module):
    """(B, 3, H, W) -> (half, quarter, coarse) of `ResNetFPN.bottom_up`, as a plain tuple for export."""

    def __init__(self, backbone: ResNetFPN) -> None:
        super().__init__()
        self.backbone = backbone

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        p = self.backbone.bottom_up(x)
        return p.half, p.quarter, p.coarse


class TopDown(nn.Module):
    """(half, quarter, coarse) -> the dense fine map (B, d1, H/2, W/2) of `ResNetFPN.top_down`."""

    def __init__(self, backbone: ResNetFPN) -> None:
        super().__init__()
        self.backbone = backbone

    def forward(self, half: Tensor, quarter: Tensor, coarse: Tensor) -> Tensor:
        return self.backbone.top_down(Pyramid(half, quarter, coarse))


def torch_runner(module: nn.Module) -> Callable[..., list[np.ndarray]]:
    def run(*inputs: np.ndarray) -> list[np.ndarray]:
        with torch.inference_mode():
            xs = [torch.from_numpy(x).contiguous(memory_format=torch.channels_last) for x in inputs]
            out = module(*xs)
        return [t.numpy() for t in (out if isinstance(out, tuple) else (out,))]
    return run


def export_onnx(module: nn.Module, inputs: tuple[Tensor, ...], path: Path, names: list[str]) -> float:
    """TorchScript-based ONNX export (opset 17); -> seconds taken. `module` must be in eval mode: the
    exporter puts it back in the mode it found it in, and a wrapper's default (training) would switch
    the model's BatchNorms to batch statistics."""
    t = time.perf_counter()
    torch.onnx.export(module, inputs, str(path), dynamo=False, opset_version=17,
                      input_names=[f"in{i}" for i in range(len(inputs))], output_names=names)
    return time.perf_counter() - t


def onnxruntime_runner(path: Path, threads: int) -> Callable[..., list[np.ndarray]]:
    import onnxruntime as ort
    opts = ort.SessionOptions()
    opts.intra_op_num_threads, opts.inter_op_num_threads = threads, 1
    opts.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    session = ort.InferenceSession(str(path), opts, providers=["CPUExecutionProvider"])
    names = [i.name for i in session.get_inputs()]

    def run(*inputs: np.ndarray) -> list[np.ndarray]:
        return list(session.run(None, dict(zip(names, inputs))))
    return run


def openvino_runner(path: Path, threads: int) -> Callable[..., list[np.ndarray]]:
    import openvino as ov
    compiled = ov.Core().compile_model(str(path), "CPU", {"INFERENCE_NUM_THREADS": threads,
                                                         "INFERENCE_PRECISION_HINT": "f32",
                                                         "PERFORMANCE_HINT": "LATENCY"})
    request = compiled.create_infer_request()

    def run(*inputs: np.ndarray) -> list[np.ndarray]:
        request.infer(list(inputs))
        return [request.get_output_tensor(i).data.copy() for i in range(len(compiled.outputs))]
    return run


def installed(name: str) -> bool:
    try:
        __import__(name)
    except ImportError:
        return False
    return True


def bound(run: Run, inputs: list[np.ndarray]) -> Callable[[], list[np.ndarray]]:
    return lambda: run(*inputs)


def same_matches(r0: MatchResult, r1: MatchResult) -> str:
    """Matches compared up to order: cells exactly, refined keypoints to 1e-3 px, confidences to 1e-4."""
    if len(r0) != len(r1):
        return f"DIFFERENT ({len(r0)} vs {len(r1)} matches)"
    o0, o1 = (np.lexsort(np.concatenate([r.coarse_keypoints0, r.coarse_keypoints1], 1).T) for r in (r0, r1))
    cells = (np.array_equal(r0.coarse_keypoints0[o0], r1.coarse_keypoints0[o1])
             and np.array_equal(r0.coarse_keypoints1[o0], r1.coarse_keypoints1[o1]))
    dk = float(np.abs(r0.keypoints1[o0] - r1.keypoints1[o1]).max(initial=0))
    dc = float(np.abs(r0.confidence[o0] - r1.confidence[o1]).max(initial=0))
    ok = cells and dk <= 1e-3 and dc <= 1e-4
    return f"{'same' if ok else 'DIFFERENT'} (cells equal {cells}, max |d kp1| {dk:.1e} px, max |d conf| {dc:.1e})"


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--threads", default="1,2", help="comma-separated thread counts")
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--match", action="store_true", help="also Matcher.match with each backend's bottom-up")
    args = ap.parse_args()
    warnings.simplefilter("ignore")
    student = Matcher.from_pretrained()
    student.resize_long_side = 640
    backbone = student.model.backbone
    a, b = load_pair(640, 480)
    x = torch.cat([normalise_images(prepare(im, None, 640, student.device).rgb, 3, None) for im in (a, b)])
    x_np = np.ascontiguousarray(x.numpy())
    with torch.inference_mode():
        pyramid = [t.contiguous().numpy() for t in BottomUp(backbone).eval()(x)]
    backends = [name for name in ("onnxruntime", "openvino") if installed(name)]
    print(f"torch {torch.__version__}; backends: {', '.join(backends) or 'none installed'}; input {tuple(x.shape)}")
    with tempfile.TemporaryDirectory() as tmp:
        paths = {"bottom_up": Path(tmp) / "bottom_up.onnx", "top_down": Path(tmp) / "top_down.onnx"}
        if backends:
            s0 = export_onnx(BottomUp(backbone).eval(), (x,), paths["bottom_up"], ["half", "quarter", "coarse"])
            s1 = export_onnx(TopDown(backbone).eval(), tuple(torch.from_numpy(p) for p in pyramid), paths["top_down"],
                             ["fine"])
            print(f"ONNX export: bottom_up {s0:.1f} s, top_down {s1:.1f} s")
        for threads in (int(t) for t in args.threads.split(",")):
            torch.set_num_threads(threads)
            for part, module, inputs in (("bottom_up", BottomUp(backbone).eval(), [x_np]),
                                         ("top_down", TopDown(backbone).eval(), pyramid)):
                runners: dict[str, Run] = {"pytorch": torch_runner(module)}
                for name in backends:
                    t = time.perf_counter()
                    runners[name] = (onnxruntime_runner if name == "onnxruntime" else openvino_runner)(
                        paths[part], threads)
                    print(f"  {name} session for {part}, {threads} thread(s): {time.perf_counter() - t:.1f} s")
                ms, out = interleaved({n: bound(r, inputs) for n, r in runners.items()}, args.repeats)
                print(f"{part}, {threads} thread(s), median of {args.repeats}:")
                for name in runners:
                    diff = max(float(np.abs(o - r).max()) for o, r in zip(out[name], out["pytorch"]))
                    print(f"  {name:12s} {ms[name]:7.1f} ms  ({ms[name] / ms['pytorch']:.2f}x pytorch, "
                          f"max |diff| {diff:.1e})")
                if part == "bottom_up" and args.match:
                    match_rows(student, a, b, runners, threads, args.repeats)


def match_rows(student: Matcher, a: np.ndarray, b: np.ndarray, runners: dict[str, Run], threads: int,
               repeats: int) -> None:
    """`Matcher.match` with the bottom-up half in each backend (the rest in PyTorch)."""
    backbone = student.model.backbone

    def matcher_with(name: str) -> Callable[[], MatchResult]:
        def call() -> MatchResult:
            student.threads = threads
            if name != "pytorch":
                run = runners[name]
                backbone.bottom_up = lambda x: Pyramid(*(torch.from_numpy(o).contiguous(  # type: ignore
                    memory_format=torch.channels_last) for o in run(np.ascontiguousarray(x.contiguous().numpy()))))
            try:
                return student.match(a, b)
            finally:
                backbone.__dict__.pop("bottom_up", None)
        return call

    ms, out = interleaved({name: matcher_with(name) for name in runners}, repeats)
    print(f"Matcher.match 640x480, bottom-up half in each backend, {threads} thread(s), median of {repeats}:")
    for name in runners:
        print(f"  {name:12s} {ms[name]:7.1f} ms  {len(out[name])} matches, vs pytorch: "
              f"{same_matches(out[name], out['pytorch'])}")


if __name__ == "__main__":
    main()
