"""The training loop: AdamW, linear warm-up then cosine decay, gradient clipping, bf16 autocast,
checkpoints with full state every few minutes and exact resume, CSV log, held-out validation, DDP.

Data order depends only on the step index (sample k of the run is synthetic seed `sample_seed(k)`), so a
resumed run sees exactly the pairs an uninterrupted run would, and N ranks split each global batch.
"""

from __future__ import annotations

import contextlib
import csv
import dataclasses
import math
import os
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Optional, Sequence

import torch
import torch.distributed as dist
from torch.nn.parallel import DistributedDataParallel
from torch.utils.data import DataLoader, Dataset, Sampler
from tqdm import tqdm

from .. import checkpoints
from ..config import preset
from ..data.mixture import TrainingMixture
from ..data.sample import PairBatch, RGBDPair, collate_pairs
from ..distill import FrozenTeacher
from ..errors import CheckpointError, InputError
from ..losses import LossWeights
from ..model import STFMNet
from ..model.xfeat import XFeatFPN
from .step import TrainingStep
from .validation import validate

TRAIN_SEED_SPACE = 10**6  # synthetic TRAIN_SEEDS; validation seeds lie above it


@dataclass
class TrainConfig:
    """Everything a run needs; stored in each checkpoint so `--resume` continues the same run.

    lr: the reference's 6e-3 at batch 64, scaled by sqrt(global batch / 64) (the linear rule of the
    reference gives 3.75e-4 at batch 4, too slow for a budget of a few thousand steps).
    """

    role: str = "teacher"  # teacher | student
    model: str = "lite"
    out_dir: str = "runs/teacher"
    teacher_checkpoint: Optional[str] = None
    # fine-tune: start from these weights (same architecture; a teacher may start from an RGB student of its
    # widths, see checkpoints.with_depth_input)
    init_checkpoint: Optional[str] = None
    # Fine-tune with every BatchNorm in eval mode: its statistics stay those of the init weights (batches
    # of 4 at a few sizes move them away from what inference then uses).
    freeze_batchnorm: bool = False
    # lite_xfeat: XFeat's pretrained CNN stays as released (no gradient, BatchNorm in eval mode); a few
    # thousand synthetic pairs would only pull its MegaDepth features towards the renderer's look.
    freeze_pretrained: bool = False
    # Fine level only: what decides the coarse matches (`STFMNet.coarse_modules`) stays the --init weights'
    # (no gradient, BatchNorm in eval mode), so the matches found are exactly theirs and only their
    # sub-pixel refinement (top-down branch, fine windows, fine transformer) is trained.
    fine_only: bool = False
    # Teacher on XFeat's backbone: only its depth encoder trains; the RGB network stays the --init student's
    # (no gradient, BatchNorm in eval mode), so the teacher is the student plus what depth adds to its maps.
    depth_only: bool = False
    use_mqd: bool = True
    use_attentive: bool = True
    batch_size: int = 4  # per process and per accumulation step
    accumulate: int = 1
    width: int = 320
    height: int = 240  # (width, height): the validation size, and the training size without size_cycle
    size_cycle: tuple[tuple[int, int], ...] = ()  # multi-scale: micro-batch m has size size_cycle[m % n]
    lr: Optional[float] = None
    weight_decay: float = 0.1
    warmup_steps: int = 200
    max_steps: int = 100_000
    max_minutes: Optional[float] = None
    grad_clip: float = 0.5
    precision: str = "bf16"  # bf16 | fp32
    checkpoint_minutes: float = 3.0
    val_every: int = 500
    val_pairs: int = 48
    texture_dir: Optional[str] = None
    photo_fraction: float = 0.5  # share of photo-plane pairs when texture_dir is given (mix v1)
    data_mix: str = "v1"  # see data/mixture.py: v1 rooms + photo planes, v2 adds the real sets' conditions
    workers: int = 1
    seed: int = 66
    first_sample: int = 0  # sample k of the run is seed sample_seed(first_sample + k): fine-tunes can see fresh pairs
    mqd_temperature: float = 2.0
    coarse_percent: float = 0.2

    @property
    def global_batch(self) -> int:
        return self.batch_size * self.accumulate * _world_size()

    @property
    def learning_rate(self) -> float:
        return self.lr if self.lr is not None else 6e-3 * math.sqrt(self.global_batch / 64)

    @property
    def variant(self) -> str:
        if self.role == "teacher":
            return "teacher"
        if not self.use_mqd:
            return "unimodal"
        return "mqd+att" if self.use_attentive else "mqd"


def sample_seed(index: int) -> int:
    """Sample index of the run -> synthetic training seed (a fixed permutation of the seed space)."""
    return (index * 2654435761 + 12345) % TRAIN_SEED_SPACE


class SeedDataset(Dataset):
    """index -> RGBDPair of seed `sample_seed(index)` from the run's data mix (``data/mixture.py``).

    sizes: the (W, H) of micro-batch m is sizes[m % len(sizes)] (m = index // batch_size), so every batch
    has one size, multi-scale training cycles through them, and the size of a sample depends only on its
    index (exact resume). Renderers are made lazily, once per worker."""

    def __init__(self, sizes: Sequence[tuple[int, int]], texture_dir: Optional[str], photo_fraction: float = 0.0,
                 mix: str = "v1", batch_size: int = 1, first_sample: int = 0) -> None:
        self.mixtures = [TrainingMixture(size, texture_dir, mix, photo_fraction) for size in sizes]
        self.batch_size, self.first_sample = batch_size, first_sample

    def __len__(self) -> int:
        return 2**62

    def __getitem__(self, index: int) -> RGBDPair:
        mixture = self.mixtures[(index // self.batch_size) % len(self.mixtures)]
        return mixture.render_pair(sample_seed(self.first_sample + index))


class StepSampler(Sampler[int]):
    """Sample indices of this rank from `first_step` on: step s, micro-batch a, rank r, item b."""

    def __init__(self, first_step: int, batch: int, accumulate: int, rank: int, world: int) -> None:
        self.first_step, self.batch, self.accumulate, self.rank, self.world = first_step, batch, accumulate, rank, world

    def __iter__(self) -> Iterator[int]:
        step = self.first_step
        while True:
            for a in range(self.accumulate):
                base = ((step * self.accumulate + a) * self.world + self.rank) * self.batch
                yield from range(base, base + self.batch)
            step += 1


def lr_factor(step: int, warmup: int, total: int) -> float:
    """Linear warm-up from 0.1, then cosine decay to 0.05 of the peak at `total`."""
    if step < warmup:
        return 0.1 + 0.9 * step / max(warmup, 1)
    progress = min(1.0, (step - warmup) / max(total - warmup, 1))
    return 0.05 + 0.95 * 0.5 * (1 + math.cos(math.pi * progress))


def _world_size() -> int:
    return dist.get_world_size() if dist.is_available() and dist.is_initialized() else 1


def _rank() -> int:
    return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0


class Trainer:
    def __init__(self, cfg: TrainConfig, device: Optional[torch.device] = None) -> None:
        self.cfg = cfg
        self.device = device or torch.device("cuda" if torch.cuda.is_available() else "cpu")
        self.rank, self.world = _rank(), _world_size()
        self.out = Path(cfg.out_dir)
        model_cfg = preset(cfg.model).replace(in_channels=4 if cfg.role == "teacher" else 3)
        torch.manual_seed(cfg.seed)
        # channels_last: oneDNN's convolutions (forward and backward) run ~25% faster on it on CPU
        self.net = STFMNet(model_cfg)
        if cfg.init_checkpoint:
            loaded = checkpoints.load_checkpoint(cfg.init_checkpoint)
            state = loaded.state_dict
            if model_cfg.in_channels == 4 and loaded.config.in_channels == 3:
                state = checkpoints.with_depth_input(state, self.net.state_dict())  # teacher of the student's widths
            checkpoints.load_into(self.net, state, cfg.init_checkpoint)
        self.frozen_modules = self._frozen_modules()
        for module in self.frozen_modules:
            module.requires_grad_(False)
        # (torch's stubs leave memory_format out of Module.to's overloads; Module.to takes it)
        self.net.to(self.device, memory_format=torch.channels_last)  # type: ignore[call-overload]
        teacher = self._load_teacher() if cfg.role == "student" and (cfg.use_mqd or cfg.use_attentive) else None
        self.step_module = TrainingStep(self.net, teacher, use_mqd=cfg.use_mqd, use_attentive=cfg.use_attentive,
                                        weights=LossWeights.indoor(), mqd_temperature=cfg.mqd_temperature,
                                        coarse_percent=cfg.coarse_percent).to(self.device)
        params = [p for p in self.net.parameters() if p.requires_grad]
        self.optimizer = torch.optim.AdamW(params, lr=cfg.learning_rate, weight_decay=cfg.weight_decay)
        self.scheduler = torch.optim.lr_scheduler.LambdaLR(
            self.optimizer, lambda s: lr_factor(s, cfg.warmup_steps, cfg.max_steps))
        self.step = 0
        self.pairs_seen = 0
        self.wall_s = 0.0
        self.engine: torch.nn.Module = self.step_module
        if self.world > 1:
            # find_unused_parameters: a batch without any ground-truth match skips the fine level
            self.engine = DistributedDataParallel(
                self.step_module, find_unused_parameters=True,
                device_ids=[self.device.index] if self.device.type == "cuda" else None)

    def _frozen_modules(self) -> list[torch.nn.Module]:
        if self.cfg.depth_only:
            encoder = getattr(self.net.backbone, "depth_encoder", None)
            if encoder is None or not self.cfg.init_checkpoint:
                raise InputError("--depth-only trains the depth encoder of a teacher on XFeat's backbone: "
                                 "give --init and --model lite_xfeat")
            backbone = self.net.backbone
            return ([module for name, module in self.net.named_children() if module is not backbone]
                    + [module for module in backbone.children() if module is not encoder])
        if self.cfg.fine_only:
            if not self.cfg.init_checkpoint:
                raise InputError("--fine-only trains the refinement of an existing model's matches: give --init")
            return self.net.coarse_modules()
        if not self.cfg.freeze_pretrained:
            return []
        if not isinstance(self.net.backbone, XFeatFPN):
            raise InputError("--freeze-pretrained needs a model with a pretrained part (--model lite_xfeat)")
        return self.net.backbone.pretrained_modules()

    def _load_teacher(self) -> FrozenTeacher:
        if not self.cfg.teacher_checkpoint:
            raise CheckpointError("student distillation needs --teacher CKPT (or --unimodal)")
        loaded = checkpoints.load_checkpoint(self.cfg.teacher_checkpoint)
        net = STFMNet(loaded.config)
        checkpoints.load_into(net, loaded.state_dict, self.cfg.teacher_checkpoint)
        return FrozenTeacher(net.to(self.device, memory_format=torch.channels_last))  # type: ignore[call-overload]

    # -- checkpoints --------------------------------------------------------------------------------
    @property
    def state_path(self) -> Path:
        return self.out / "last.ckpt"

    def save(self) -> None:
        if self.rank != 0:
            return
        self.out.mkdir(parents=True, exist_ok=True)
        state = {"state_dict": self.net.state_dict(), "stfm_config": self.net.config.to_dict(),
                 "optimizer": self.optimizer.state_dict(), "scheduler": self.scheduler.state_dict(),
                 "step": self.step, "pairs_seen": self.pairs_seen, "wall_s": self.wall_s,
                 "torch_rng": torch.get_rng_state(),
                 "train_config": dataclasses.asdict(self.cfg)}
        tmp = self.state_path.with_suffix(".tmp")
        torch.save(state, tmp)
        tmp.replace(self.state_path)
        checkpoints.save_model(self.out / "model.pt", self.net.state_dict(), self.net.config, self.meta())

    def meta(self) -> dict:
        """Provenance stored in model.pt. steps / pairs / wall time count this run only (not `init`'s)."""
        cfg = self.cfg
        if cfg.data_mix == "v2":
            data = ("synthetic mix v2 (data/mixture.py): rotated rooms, photo planes (mild and wide: scale 0.5-2x, "
                    "rotation +-30 deg, tilt <= 70 deg), streets and corridors with forward motion, appearance "
                    "changes" + (f"; photos from {cfg.texture_dir}" if cfg.texture_dir else "; procedural textures"))
        else:
            data = "synthetic RGB-D rooms" + (f" with photo textures and {cfg.photo_fraction:.0%} photo-plane "
                                              f"pairs from {cfg.texture_dir}" if cfg.texture_dir
                                              else " with procedural textures")
        return {"role": cfg.role, "variant": cfg.variant, "init": cfg.init_checkpoint, "steps": self.step,
                "pairs_seen": self.pairs_seen, "wall_time_s": round(self.wall_s, 1), "global_batch": cfg.global_batch,
                "image_size": [cfg.width, cfg.height],
                "size_cycle": [list(size) for size in cfg.size_cycle], "precision": cfg.precision,
                "data_mix": cfg.data_mix, "first_sample": cfg.first_sample,
                "data": data, "device": str(self.device), "world_size": self.world}

    def resume(self) -> bool:
        if not self.state_path.exists():
            return False
        state = checkpoints.read_file(self.state_path)
        self.net.load_state_dict(state["state_dict"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.scheduler.load_state_dict(state["scheduler"])
        self.step, self.pairs_seen, self.wall_s = state["step"], state["pairs_seen"], state["wall_s"]
        torch.set_rng_state(state["torch_rng"])
        return True

    # -- loop ---------------------------------------------------------------------------------------
    def loader(self) -> Iterator[PairBatch]:
        cfg = self.cfg
        sampler = StepSampler(self.step, cfg.batch_size, cfg.accumulate, self.rank, self.world)
        sizes = cfg.size_cycle or ((cfg.width, cfg.height),)
        dl = DataLoader(SeedDataset(sizes, cfg.texture_dir, cfg.photo_fraction, cfg.data_mix, cfg.batch_size,
                                    cfg.first_sample),
                        batch_size=cfg.batch_size,
                        sampler=sampler, num_workers=cfg.workers, collate_fn=collate_pairs,
                        persistent_workers=cfg.workers > 0, prefetch_factor=4 if cfg.workers > 0 else None)
        return iter(dl)

    def autocast(self) -> contextlib.AbstractContextManager:
        if self.cfg.precision == "bf16":
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return contextlib.nullcontext()

    def train_step(self, micro_batches: list[PairBatch]) -> dict[str, float]:
        self.step_module.train()
        if self.cfg.freeze_batchnorm:
            for module in self.net.modules():
                if isinstance(module, torch.nn.modules.batchnorm._BatchNorm):
                    module.eval()
        for module in self.frozen_modules:
            module.eval()
        self.optimizer.zero_grad(set_to_none=True)
        logged: dict[str, float] = {}
        for k, batch in enumerate(micro_batches):
            # The random ground-truth padding of the fine level depends only on which micro-batch of the
            # run this is, so N ranks and one process accumulating N micro-batches draw the same matches.
            micro_index = (self.step * self.cfg.accumulate + k) * self.world + self.rank
            self.step_module.generator.manual_seed(self.cfg.seed * 1_000_003 + micro_index)
            sync = (contextlib.nullcontext() if not isinstance(self.engine, DistributedDataParallel)
                    or k == len(micro_batches) - 1 else self.engine.no_sync())
            with sync:
                with self.autocast():
                    terms = self.engine(batch.to(self.device))
                if terms.total.requires_grad:  # not when --fine-only meets a batch without ground-truth matches
                    (terms.total / len(micro_batches)).backward()
            for name, value in terms.as_floats().items():
                logged[name] = logged.get(name, 0.0) + value / len(micro_batches)
        logged["grad_norm"] = float(torch.nn.utils.clip_grad_norm_(self.net.parameters(), self.cfg.grad_clip))
        self.optimizer.step()
        self.scheduler.step()
        self.step += 1
        self.pairs_seen += self.cfg.global_batch
        return logged

    def run(self) -> Path:
        cfg = self.cfg
        deadline = None if cfg.max_minutes is None else time.monotonic() + cfg.max_minutes * 60
        batches = self.loader()
        log_path = self.out / "log.csv"
        self.out.mkdir(parents=True, exist_ok=True)
        bar = tqdm(total=cfg.max_steps, initial=self.step, disable=self.rank != 0, desc=f"train {cfg.variant}",
                   dynamic_ncols=True)
        last_ckpt = time.monotonic()
        started = time.monotonic()
        base_wall = self.wall_s
        validated_at: Optional[int] = None
        try:
            while self.step < cfg.max_steps and (deadline is None or time.monotonic() < deadline):
                logged = self.train_step([next(batches) for _ in range(cfg.accumulate)])
                self.wall_s = base_wall + time.monotonic() - started
                if not all(math.isfinite(v) for v in logged.values()):
                    raise FloatingPointError(f"non-finite loss at step {self.step}: {logged}")
                row = {"step": self.step, "pairs_seen": self.pairs_seen, "wall_s": round(self.wall_s, 1),
                       "lr": self.scheduler.get_last_lr()[0], **{k: round(v, 5) for k, v in logged.items()}}
                if self.step % cfg.val_every == 0 or self.step == cfg.max_steps:
                    row.update(self.validate())
                    validated_at = self.step
                self._log(log_path, row)
                bar.update(1)
                bar.set_postfix(loss=f"{logged['total']:.3f}")
                if time.monotonic() - last_ckpt > cfg.checkpoint_minutes * 60:
                    self.save()
                    last_ckpt = time.monotonic()
            if validated_at != self.step:  # stopped by the time limit: validate where it stopped
                self._log(log_path, {"step": self.step, "pairs_seen": self.pairs_seen,
                                     "wall_s": round(self.wall_s, 1), **self.validate()})
            self.save()
        finally:
            bar.close()
        return self.out / "model.pt"

    def validate(self) -> dict[str, float]:
        if self.rank != 0 or self.cfg.val_pairs <= 0:
            return {}
        return validate(self.net, self.cfg.val_pairs, self.cfg.width, self.cfg.height, self.cfg.texture_dir,
                        self.device)

    def _log(self, path: Path, row: dict) -> None:
        if self.rank != 0:
            return
        fields = ["step", "pairs_seen", "wall_s", "lr", "total", "coarse", "fine", "mqd", "attentive", "grad_norm",
                  "val_auc5", "val_auc10", "val_auc20", "val_precision", "val_matches"]
        new = not path.exists()
        with path.open("a", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=fields, extrasaction="ignore")
            if new:
                writer.writeheader()
            writer.writerow(row)


def init_distributed() -> Optional[torch.device]:
    """Join the torchrun process group when launched by torchrun (gloo on CPU, nccl on CUDA)."""
    if "RANK" not in os.environ or "WORLD_SIZE" not in os.environ or int(os.environ["WORLD_SIZE"]) < 2:
        return None
    use_cuda = torch.cuda.is_available()
    dist.init_process_group("nccl" if use_cuda else "gloo")
    if use_cuda:
        local = int(os.environ.get("LOCAL_RANK", 0))
        torch.cuda.set_device(local)
        return torch.device("cuda", local)
    return torch.device("cpu")


__all__ = ["TRAIN_SEED_SPACE", "TrainConfig", "Trainer", "init_distributed", "sample_seed"]
