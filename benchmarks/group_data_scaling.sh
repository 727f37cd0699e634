#!/usr/bin/env bash
# Does more expert data close the group study's gap to the perfect policy? (issue 3)
#
#   bash benchmarks/group_data_scaling.sh DEST [RUNS ...]
#
# For each RUNS (runs per dataset, default 400 1600) one train.py process, all sharing the GPU,
# trains the CNN and the joint VAE (procedure 1) with our learning settings (Adam 1e-3, KL weight
# 1e-4, periodic action loss) at 64x64 and scores them in closed loop beside perfect and random;
# one more process trains procedures 2 and 3 on the first size. The zero-action samples kept grow
# with the data (5 per run, the mix of the 100-run dataset). Batch and epochs per size are below.
# Each run folder (without its dataset) and its log go to DEST.
set -u
DEST=${1:?usage: group_data_scaling.sh DEST [RUNS ...]}
shift
SIZES=${*:-400 1600}
ROOT=${ROOT:-runs/scaling}
LIMIT=${LIMIT:-520}  # seconds per process
mkdir -p "$DEST" "$ROOT"
export XLA_FLAGS=${XLA_FLAGS:---xla_gpu_triton_gemm_any=true}
export XLA_PYTHON_CLIENT_PREALLOCATE=false  # several processes share the card
export TQDM_MININTERVAL=${TQDM_MININTERVAL:-30}
OURS="--config.study.learning_rate=1e-3 --config.study.kl_weight=1e-4 --config.study.action_loss=wrapped"

variant() {  # name runs models batch epochs
  local name=$1 runs=$2 models=$3 batch=$4 epochs=$5
  SECONDS=0
  timeout "$LIMIT" python train.py --preset gpu $OURS --config.policies= \
    --config.data.num_runs="$runs" --config.data.zero_action_target=$((5 * runs)) \
    --config.study.models="$models" --config.study.batch_size="$batch" \
    --config.study.epochs="$epochs" --config.study.image_epochs="$epochs" \
    --config.run_dir="$ROOT/$name" >"$DEST/$name.log" 2>&1
  echo "[$name] exit $? after ${SECONDS}s" | tee -a "$DEST/$name.log"
  tar czf "$DEST/$name.tgz" --exclude=data -C "$ROOT" "$name"
}

first=""
for runs in $SIZES; do
  first=${first:-$runs}
  if [ "$runs" -ge 1000 ]; then batch=256 epochs=30; else batch=128 epochs=60; fi
  variant "r$runs" "$runs" cnn,vae1 "$batch" "$epochs" &
done
variant "r$first-procedures23" "$first" vae2,vae3 128 40 &
wait
for log in "$DEST"/*.log; do echo "== $log"; grep -A10 "^policy " "$log" | head -12; done
