#!/usr/bin/env bash
# Does more expert data, or exact augmentation, close the group study's gap? (issue 3)
#
#   bash benchmarks/group_data_scaling.sh DEST [VARIANT ...]
#
# VARIANT is NAME:RUNS:MODELS:BATCH:EPOCHS:AUGMENT, MODELS joined by '+', e.g.
#   r400-aug:400:cnn+vae1:128:60:dihedral
# One train.py process per variant, all sharing the GPU, trains those models with our learning
# settings (Adam 1e-3, KL weight 1e-4, periodic action loss) at 64x64 and scores them in closed
# loop beside perfect and random. The zero-action samples kept grow with the data (5 per run, the
# mix of the 100-run dataset). Each run folder (without its dataset) and its log go to DEST.
set -u
DEST=${1:?usage: group_data_scaling.sh DEST [NAME:RUNS:MODELS:BATCH:EPOCHS:AUGMENT ...]}
shift
VARIANTS=${*:-r400:400:cnn+vae1:128:60:none r1600:1600:cnn+vae1:256:30:none}
ROOT=${ROOT:-runs/scaling}
LIMIT=${LIMIT:-520}  # seconds per process
mkdir -p "$DEST" "$ROOT"
export XLA_FLAGS=${XLA_FLAGS:---xla_gpu_triton_gemm_any=true}
export XLA_PYTHON_CLIENT_PREALLOCATE=false  # several processes share the card
export TQDM_MININTERVAL=${TQDM_MININTERVAL:-30}
OURS="--config.study.learning_rate=1e-3 --config.study.kl_weight=1e-4 --config.study.action_loss=wrapped"

variant() {  # NAME:RUNS:MODELS:BATCH:EPOCHS:AUGMENT
  local name runs models batch epochs aug
  IFS=: read -r name runs models batch epochs aug <<<"$1"
  SECONDS=0
  timeout "$LIMIT" python train.py --preset gpu $OURS --config.policies= \
    --config.data.num_runs="$runs" --config.data.zero_action_target=$((5 * runs)) \
    --config.study.models="${models//+/,}" --config.study.batch_size="$batch" \
    --config.study.epochs="$epochs" --config.study.image_epochs="$epochs" \
    --config.study.augment="$aug" --config.run_dir="$ROOT/$name" >"$DEST/$name.log" 2>&1
  echo "[$name] exit $? after ${SECONDS}s" | tee -a "$DEST/$name.log"
  tar czf "$DEST/$name.tgz" --exclude=data -C "$ROOT" "$name"
}

for spec in $VARIANTS; do variant "$spec" & done
wait
for log in "$DEST"/*.log; do echo "== $log"; grep -A10 "^policy " "$log" | head -12; done
