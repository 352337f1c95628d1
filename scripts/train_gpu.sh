#!/usr/bin/env bash
# One prepared training run on a GPU machine, with that machine's own python3 and PYTHONPATH=. (no venv,
# no package registry needed): fine-tune the student at the matcher's formats (640x480, and 1008x304, KITTI's
# under the pixel cap) on data mix v1+v2 for a fixed wall time,
# bf16 autocast on CUDA, checkpoints every 2 minutes; bring OUT/model.pt back.
#   scripts/train_gpu.sh [MINUTES] [GPUS] [OUT] [INIT] [MODEL]
# MODEL: a preset of stfm_core/config.py, the one INIT was trained as: lite_xfeat (the default, the
# embedded student's; XFeat's CNN is trained end to end with the rest) or lite (a student with its own
# backbone; `python -m stfm_core.training.xfeat_init` turns one into a lite_xfeat INIT).
# Resumable: run it again with the same OUT and it continues from OUT/last.ckpt.
set -euo pipefail
cd "$(dirname "$0")/.."
MINUTES=${1:-5}
GPUS=${2:-1}
OUT=${3:-runs/gpu/student}
INIT=${4:-stfm_core/weights/student_lite.pt}
MODEL=${5:-lite_xfeat}
PY=${PYTHON:-python3}
export PYTHONPATH=.${PYTHONPATH:+:$PYTHONPATH}
if ! "$PY" -c "import torch, cv2, numpy, tqdm" 2>/dev/null; then
  echo "train_gpu.sh: $PY lacks one of torch, opencv (cv2), numpy, tqdm" >&2
  exit 2
fi
PHOTOS=../shared/data/train-photos
TEX=()
[ -d "$PHOTOS" ] && TEX=(--texture-dir "$PHOTOS")
WORKERS=$(( $(nproc) / GPUS - 1 ))
[ "$WORKERS" -lt 1 ] && WORKERS=1
# Ground-truth supervision only: the embedded teacher is this student plus a depth encoder trained alone
# (model card, seventeenth session); its coarse distributions are within a KL of ~1e-3 of the student's,
# so distilling from it would teach the student itself.
"$PY" -m torch.distributed.run --standalone --nproc_per_node "$GPUS" -m stfm_core.cli train student \
  --model "$MODEL" --unimodal --init "$INIT" --out "$OUT" --size 640 480 --size-cycle 640x480 1008x304 --data-mix v1+v2 --batch-size 8 --workers "$WORKERS" \
  --lr 4e-4 --warmup 100 --steps 20000 --minutes "$MINUTES" --checkpoint-minutes 2 --val-every 1000 \
  --val-pairs 32 --resume "${TEX[@]}"
ls -l "$OUT/model.pt"
