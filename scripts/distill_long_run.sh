#!/usr/bin/env bash
# Start or continue the long distillation run (preset hift_distill_nanotrack_v3) in the background,
# at the lowest CPU priority, one thread (THREADS=N: N threads, e.g. while nothing else runs),
# detached from the terminal; progress (tqdm bar with pairs
# seen and remaining time, then the summary line) goes to RUN/train.log.
#
# usage, from the repository root (../shared beside it):
#   scripts/distill_long_run.sh [RUN_FOLDER]      # default ../runs/distill_d64; resumes when RUN holds a checkpoint
# prints the PID; stop it with `kill PID` (it checkpoints and exits; the same command continues it).
set -euo pipefail
run=${1:-../runs/distill_d64}
mkdir -p "$run"
threads=${THREADS:-1}
args=(train --out "$run" --threads "$threads")
if [ -f "$run/checkpoints/latest.pt" ]; then  # (a run that stopped before its first checkpoint starts anew)
  args+=(--resume)
else
  args+=(--config hift_distill_nanotrack_v3)
fi
# idle OpenMP threads sleep instead of spinning, so the run yields its cores at once to other programs
export OMP_NUM_THREADS=$threads OMP_WAIT_POLICY=PASSIVE PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}"
# the student's trunk: NanoTrack v3's weights (the shared data folder's copy unless set)
export HIFT_NANOTRACK_V3_DIR="${HIFT_NANOTRACK_V3_DIR:-$PWD/../shared/peers/nanotrack_v3}"
nohup nice -n 19 python -m hift "${args[@]}" >>"$run/train.log" 2>&1 </dev/null &
echo $! | tee "$run/pid"
