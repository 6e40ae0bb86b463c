#!/usr/bin/env bash
# The distillation-gap curve of a run: scripts/distill_gap.py on each RUN/checkpoints/epoch_NNN.pt
# not measured yet (one JSON line each in RUN/gap/gap.jsonl), then the table over pairs seen.
#
# usage, from the repository root (../shared beside it):
#   scripts/distill_curve.sh [RUN_FOLDER] [distill_gap.py options]   # default /work/runs/distill_d64
# e.g. scripts/distill_curve.sh /work/runs/distill_d64 --param lr=0.15
# EVERY=N measures only the epochs that are multiples of N (default 1: all).
# Runs at the lowest CPU priority on one thread, beside the training.
set -euo pipefail
run=${1:-/work/runs/distill_d64}; shift $(( $# >= 1 ? 1 : 0 ))
mkdir -p "$run/gap"
export OMP_NUM_THREADS=1 PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}"
for ckpt in "$run"/checkpoints/epoch_*.pt; do
  [ -e "$ckpt" ] || continue
  epoch=$(basename "$ckpt" .pt); epoch=$((10#${epoch#epoch_}))
  (( epoch % ${EVERY:-1} == 0 )) || continue
  if [ -f "$run/gap/gap.jsonl" ] && grep -q "\"checkpoint\": \"$ckpt\"" "$run/gap/gap.jsonl"; then continue; fi
  nice -n 19 python scripts/distill_gap.py "$ckpt" --teacher-boxes "$run/gap/teacher_boxes.npz" \
    --json "$run/gap/gap.jsonl" "$@"
done
python - "$run/gap/gap.jsonl" <<'PY'
import json, sys
rows = sorted((json.loads(line) for line in open(sys.argv[1]) if line.strip()), key=lambda r: r["pairs_seen"])
print("| pairs seen | box IoU mean / median | IoU > 0.5 | score correlation | tracking AUC real / synthetic | checkpoint |")
print("| ---: | ---: | ---: | ---: | ---: | --- |")
for r in rows:
    track = f"{r['track_real']:.3f} / {r['track_synthetic']:.3f}" if "track_real" in r else "-"
    print(f"| {r['pairs_seen']:,} | {r['iou_mean']:.3f} / {r['iou_median']:.3f} | {r['iou_above_0.5']:.2f} "
          f"| {r['correlation_mean']:.3f} | {track} | {r['checkpoint'].rsplit('/', 1)[-1]} |")
PY
