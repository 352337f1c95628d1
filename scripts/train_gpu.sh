#!/usr/bin/env bash
# One shot on a GPU machine: set up the venv if needed, train the teacher then the distilled student
# for a fixed wall time each, bf16 autocast on CUDA, and leave model.pt files under runs/gpu/.
#   scripts/train_gpu.sh [TEACHER_MINUTES] [STUDENT_MINUTES] [GPUS]
# Resumable: run it again and both stages continue from their last checkpoint.
set -euo pipefail
cd "$(dirname "$0")/.."
TEACHER_MIN=${1:-5}
STUDENT_MIN=${2:-5}
GPUS=${3:-1}
make venv >/dev/null
PHOTOS=../shared/data/train-photos
TEX=$([ -d "$PHOTOS" ] && echo "--texture-dir $PHOTOS" || echo "")
RUN=".venv/bin/python -m torch.distributed.run --standalone --nproc_per_node $GPUS -m stfm_core.cli train"
COMMON="--batch-size 8 --workers 6 --steps 20000 --warmup 300 --val-every 1000 --resume $TEX"
$RUN teacher --out runs/gpu/teacher --minutes "$TEACHER_MIN" $COMMON
$RUN student --teacher runs/gpu/teacher/model.pt --out runs/gpu/student --minutes "$STUDENT_MIN" $COMMON
ls -l runs/gpu/teacher/model.pt runs/gpu/student/model.pt
