#!/usr/bin/env bash
# Selection score of one tracker configuration, on training data only (MODEL.md, "HiFT on
# NanoTrack v3's trunk"): TRE runs (3 per sequence) of the held-out training sequences Biker, S0310,
# BMX3 and Gull1, and one pass over the 8 synthetic validation sequences;
#   score = 0.7 x real TRE AUC + 0.3 x synthetic AUC   (hift convention)
#
# usage, from the repository root (../shared beside it):
#   scripts/selection_score.sh NAME TRACKER [WEIGHTS|-] [--param k=v ...]
#   scripts/selection_score.sh candidate hift runs/x/checkpoints/epoch_001.pt --param lr=0.15
#   scripts/selection_score.sh nano3 nano3 -
# Writes selection/{real,synth}/... and selection/json/, and appends one line to selection/scores.txt.
set -euo pipefail
name=$1; tracker=$2; weights=${3:--}; shift $(( $# >= 3 ? 3 : $# ))
shared=${HIFT_SHARED:-../shared}
out=${HIFT_SELECTION_DIR:-selection}
mkdir -p "$out/json"
if [ ! -d "$out/synthetic_val" ]; then
  python -c "from pathlib import Path; from hift.data.synthetic import write_synthetic_set as w; w(Path('$out/synthetic_val'))"
fi
w=(); [ "$weights" != "-" ] && w=(--weights "$weights")
sequences=Biker,S0310,BMX3,Gull1
python -m hift test --dataset folder --root "$shared/data/train/sequences" --sequences "$sequences" --segments 3 \
  --tracker "$tracker" "${w[@]}" --name "$name" --results "$out/real" --threads 2 --quiet "$@"
python -m hift test --dataset folder --root "$out/synthetic_val" --tracker "$tracker" "${w[@]}" --name "$name" \
  --results "$out/synth" --threads 2 --quiet "$@"
python -m hift eval --dataset folder --root "$shared/data/train/sequences" --sequences "$sequences" --segments 3 \
  --results "$out/real" --tracker "$name" --json "$out/json/real_$name.json" --quiet >/dev/null
python -m hift eval --dataset folder --root "$out/synthetic_val" --results "$out/synth" --tracker "$name" \
  --json "$out/json/synth_$name.json" --quiet >/dev/null
python - "$name" "$out" <<'PY'
import json, sys
name, out = sys.argv[1:]
real = json.load(open(f"{out}/json/real_{name}.json"))["trackers"][name]
synth = json.load(open(f"{out}/json/synth_{name}.json"))["trackers"][name]
line = (f"{name}: score {0.7 * real['success_auc'] + 0.3 * synth['success_auc']:.3f} "
        f"real {real['success_auc']:.3f} (P@20 {real['precision_20']:.3f}) synth {synth['success_auc']:.3f}")
print(line)
with open(f"{out}/scores.txt", "a") as scores:
    scores.write(line + "\n")
PY
