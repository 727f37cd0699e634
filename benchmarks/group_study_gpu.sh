#!/usr/bin/env bash
# The group study (issue 3) on one GPU, its models trained by parallel processes sharing one run
# folder (one model at batch 32 leaves most of the card idle):
#
#   bash benchmarks/group_study_gpu.sh DEST VARIANT [train.py overrides...]
#
# 1. `train.py --stop-after collect` collects the dataset; 2. vae1+cnn in one process, and the
# image branch then vae2 in another, while vae3 starts as soon as the shared image branch is
# finished (representations/image_branch/finished.json); 3. `train.py` again reuses everything
# and evaluates. The run folder is $RUNS/VARIANT; a tarball of it without the dataset
# (re-collected bit for bit from its seed) goes to DEST, with the logs, so a run cut short by a
# time limit can be resumed from its finished representations (representations/<model>/).
set -u
DEST=${1:?usage: group_study_gpu.sh DEST VARIANT [overrides...]}
NAME=${2:?usage: group_study_gpu.sh DEST VARIANT [overrides...]}
shift 2
RUNS=${RUNS:-runs/gpu-study}
PRESET=${PRESET:-paper}
RUN="$RUNS/$NAME"
LOGS="$DEST/$NAME-logs"
mkdir -p "$LOGS" "$RUNS"
export XLA_FLAGS=${XLA_FLAGS:---xla_gpu_triton_gemm_any=true}
export XLA_PYTHON_CLIENT_PREALLOCATE=false  # several processes share the card
export TQDM_MININTERVAL=${TQDM_MININTERVAL:-30}  # keep the logs short
train() { python train.py --preset "$PRESET" "$@" --config.run_dir="$RUN"; }
pack() { tar czf "$DEST/$NAME.tgz" --exclude=data -C "$RUNS" "$NAME"; }
trap pack EXIT
trap 'exit 143' TERM  # a time limit still leaves the tarball

SECONDS=0
train "$@" --stop-after collect >"$LOGS/collect.log" 2>&1 || { tail "$LOGS/collect.log"; exit 1; }
echo "[$NAME] collect done at ${SECONDS}s"
train "$@" --stop-after pretrain --models vae1,cnn >"$LOGS/vae1_cnn.log" 2>&1 &
train "$@" --stop-after pretrain --models vae2 >"$LOGS/vae2.log" 2>&1 &
vae2_pid=$!
(
  # If the vae2 process dies first, vae3 trains the image branch itself.
  until [ -f "$RUN/representations/image_branch/finished.json" ]; do
    kill -0 "$vae2_pid" 2>/dev/null || break
    sleep 5
  done
  train "$@" --stop-after pretrain --models vae3 >"$LOGS/vae3.log" 2>&1
) &
wait
echo "[$NAME] pretrain done at ${SECONDS}s"
train "$@" >"$LOGS/evaluate.log" 2>&1
echo "[$NAME] evaluate done at ${SECONDS}s"
tail -12 "$LOGS/evaluate.log"
