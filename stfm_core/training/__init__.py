"""Training: teacher, distilled student, ablation variants; DDP-ready, resumable."""

from .trainer import TrainConfig, Trainer

__all__ = ["TrainConfig", "Trainer"]
