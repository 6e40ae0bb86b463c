#!/usr/bin/env bash
# Speed of the shipped model beside busy processes, as a ratio of its speed on the same machine
# with nothing added, for the default backend and each OpenVINO setting that could change it.
#
#   scripts/busy_cpu_bench.sh [OUT_DIR] [ROUNDS]       (default: busy_cpu_bench_out, 3)
#
# Each round runs every variant in each condition back to back (interleaved, so drift in the
# machine's other load touches all of them alike):
#   quiet  nothing added;
#   busy1  beside one busy process (`python -c "while 1: pass"`, nice 0);
#   busy   beside two busy processes (nice 0);
#   nice   beside two busy processes at nice 19 (like a background training run).
# With STEPS=1 it times instead the OpenVINO search step alone for STEP_SECONDS (default 10) and
# writes steps.txt: round, variant, condition, wall ms, CPU ms (all threads) and context switches
# per step (the CPU time shows whether threads spin, the switches how often they wait).
# One run is `hift bench --threads 2 --frames 40 --repeats 3` (its median FPS); this script's own
# busy processes are ended by their ids on exit. The summary ($OUT_DIR/summary.txt) gives per
# variant the median over rounds of: FPS per condition, its ratio to quiet (each round's pair),
# and quiet FPS against the `openvino_prev` variant of the same round. runs.txt has one line per
# run: round, variant, condition, FPS, 1-minute load average before it, OpenVINO inference threads.
#
# Variants (VARIANTS to pick some, space separated; CONDITIONS likewise):
#   default        the library as it is (`--backend openvino`, its compile_settings)
#   openvino_prev  OpenVINO as compiled before (latency hint, 2 inference threads, f32 only)
#   pin_off, threads1, streams1, core_any, ht_off, part_auto, part_static: openvino_prev plus
#                  one property (ENABLE_CPU_PINNING=False, INFERENCE_NUM_THREADS=1, NUM_STREAMS=1,
#                  SCHEDULING_CORE_TYPE=ANY_CORE, ENABLE_HYPER_THREADING=False,
#                  TBB_PARTITIONER=AUTO / STATIC)
#   fused          `--backend fused` (OpenMP threads sleeping when idle)
#   auto           `--backend auto` with a private cache (measures the choice itself)
# Properties are set by replacing hift.deploy.openvino.compile_settings in the benchmarking
# process only (the library has no switch for them). Needs the openvino extra.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT_DIR=${1:-busy_cpu_bench_out}
ROUNDS=${2:-3}
VARIANTS=${VARIANTS:-"default openvino_prev pin_off threads1 part_auto part_static streams1 ht_off fused"}
CONDITIONS=${CONDITIONS:-"quiet busy1 busy nice"}
BENCH_ARGS=(bench --threads 2 --frames 40 --repeats 3 --quiet)
PYTHON=${PYTHON:-python}
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}"
mkdir -p "$OUT_DIR"
OUT_DIR=$(cd "$OUT_DIR" && pwd)

# the previous compile settings; "T" is the thread count
PREV='"PERFORMANCE_HINT": "LATENCY", "INFERENCE_NUM_THREADS": "T", "INFERENCE_PRECISION_HINT": "f32"'
settings_of() {
  case "$1" in
    openvino_prev) echo "{$PREV}" ;;
    pin_off) echo "{$PREV, \"ENABLE_CPU_PINNING\": false}" ;;
    threads1) echo "{${PREV/\"T\"/1}}" ;;
    streams1) echo "{$PREV, \"NUM_STREAMS\": 1}" ;;
    core_any) echo "{$PREV, \"SCHEDULING_CORE_TYPE\": \"ANY_CORE\"}" ;;
    ht_off) echo "{$PREV, \"ENABLE_HYPER_THREADING\": false}" ;;
    part_auto) echo "{$PREV, \"TBB_PARTITIONER\": \"AUTO\"}" ;;
    part_static) echo "{$PREV, \"TBB_PARTITIONER\": \"STATIC\"}" ;;
    *) echo "" ;;
  esac
}
cache_of() {  # auto gets a private cache, so that it measures its choice in this run
  if [ "$1" = auto ]; then echo "$OUT_DIR/cache_auto"; else echo "${HIFT_CACHE_DIR:-$HOME/.cache/hift}"; fi
}
backend_of() {
  case "$1" in fused) echo fused ;; auto) echo auto ;; *) echo openvino ;; esac
}

# PRELUDE: compile_settings replaced by $BUSY_OV_SETTINGS (JSON) when it is set, and
# says the inference threads OpenVINO was compiled with; BENCH_RUNNER runs `hift ARGS` after it
PRELUDE='
import json, os, sys
from hift.cli import main as cli
cli.share_cpu_fairly()  # as `hift` does, before torch loads
import hift.deploy.openvino as ov
settings, library = os.environ.get("BUSY_OV_SETTINGS"), ov.compile_settings
def replaced(threads=None, free_cores=None):
    if settings:  # fixed settings: free_cores ignored
        import torch
        count = int(threads or torch.get_num_threads())
        chosen = {key: (count if value == "T" else value) for key, value in json.loads(settings).items()}
    else:
        chosen = library(threads, free_cores)
    print("busy_cpu_bench: openvino threads", chosen.get("INFERENCE_NUM_THREADS"), file=sys.stderr)
    return chosen
ov.compile_settings = replaced
'
BENCH_RUNNER="$PRELUDE"$'\n''sys.exit(cli.main(sys.argv[1:]))'
# the search step alone, for STEP_SECONDS: wall and CPU milliseconds and context switches per step
STEP_RUNNER="$PRELUDE"'
import glob, time
import numpy as np
from hift.deploy.bench import load_bench_model

def switches():
    total = 0
    for path in glob.glob("/proc/self/task/*/status"):
        try:
            total += sum(int(line.split()[1]) for line in open(path) if "ctxt_switches" in line)
        except OSError:
            pass
    return total

backend = ov.make_openvino_backend(load_bench_model(None)[0], threads=int(sys.argv[1]))
rng = np.random.default_rng(0)
backend.set_template(backend.template(rng.integers(0, 256, (127, 127, 3), dtype=np.uint8)))
search = rng.integers(0, 256, (287, 287, 3), dtype=np.uint8)
backend.predict(search)
steps, end = 0, time.time() + float(sys.argv[2])
wall, cpu, switched = time.perf_counter(), time.process_time(), switches()
while time.time() < end:
    backend.predict(search)
    steps += 1
wall, cpu, switched = time.perf_counter() - wall, time.process_time() - cpu, switches() - switched
used = backend.search_model.get_property("INFERENCE_NUM_THREADS")
print(f"{1e3 * wall / steps:.1f} {1e3 * cpu / steps:.1f} {switched / steps:.0f} threads {used}")
'

LOAD_PIDS=()
stop_load() {
  local pid
  for pid in "${LOAD_PIDS[@]}"; do kill "$pid" 2>/dev/null || true; wait "$pid" 2>/dev/null || true; done
  LOAD_PIDS=()
}
trap stop_load EXIT
start_load() {  # $1: nice level of the busy processes, $2: how many
  local i
  for i in $(seq 1 "$2"); do nice -n "$1" "$PYTHON" -c "while 1: pass" & LOAD_PIDS+=($!); done
  sleep 1
}

if [ "${STEPS:-0}" = 1 ]; then  # the search step alone (OpenVINO variants), not hift bench
  for round in $(seq 1 "$ROUNDS"); do
    for variant in $VARIANTS; do
      [ "$(backend_of "$variant")" = openvino ] || continue
      for condition in $CONDITIONS; do
        case "$condition" in busy1) start_load 0 1 ;; busy) start_load 0 2 ;; nice) start_load 19 2 ;; esac
        step=$(BUSY_OV_SETTINGS="$(settings_of "$variant")" "$PYTHON" -c "$STEP_RUNNER" 2 "${STEP_SECONDS:-10}" 2>/dev/null | tail -1)
        stop_load
        echo "$round $variant $condition $step" | tee -a "$OUT_DIR/steps.txt"
      done
    done
  done
  exit 0
fi

for round in $(seq 1 "$ROUNDS"); do
  for variant in $VARIANTS; do
    for condition in $CONDITIONS; do
      case "$condition" in busy1) start_load 0 1 ;; busy) start_load 0 2 ;; nice) start_load 19 2 ;; esac
      json="$OUT_DIR/r${round}_${variant}_${condition}.json"
      read -r load1 _ < /proc/loadavg
      if HIFT_CACHE_DIR="$(cache_of "$variant")" BUSY_OV_SETTINGS="$(settings_of "$variant")" \
         "$PYTHON" -c "$BENCH_RUNNER" "${BENCH_ARGS[@]}" --backend "$(backend_of "$variant")" --json "$json" \
         > "$OUT_DIR/r${round}_${variant}_${condition}.log" 2>&1; then
        fps=$("$PYTHON" -c "import json,sys; print(json.load(open(sys.argv[1]))['fps'])" "$json")
      else
        fps=nan
      fi
      stop_load
      # (no such line for the fused backend: grep finds nothing, which is not an error here)
      ov_threads=$({ grep -o "openvino threads [0-9]*" "$OUT_DIR/r${round}_${variant}_${condition}.log" || true; } | tail -1 | awk '{print $3}')
      echo "$round $variant $condition $fps $load1 ${ov_threads:--}" | tee -a "$OUT_DIR/runs.txt"
    done
  done
done

"$PYTHON" - "$OUT_DIR/runs.txt" "$OUT_DIR/summary.txt" <<'EOF'
import collections, math, statistics, sys

runs = collections.defaultdict(dict)  # (round, variant) -> {condition: fps}
order = []
for line in open(sys.argv[1]):
    round_, variant, condition, fps = line.split()[:4]
    runs[(round_, variant)][condition] = float(fps)
    if variant not in order:
        order.append(variant)
rounds = sorted({key[0] for key in runs})

def median(values):
    values = [v for v in values if not math.isnan(v)]
    return statistics.median(values) if values else float("nan")

lines = [f"rounds: {len(rounds)}; medians over rounds; ratios are each round's pair"]
for variant in order:
    per = [runs.get((r, variant), {}) for r in rounds]
    fields = []
    for condition in ("quiet", "busy1", "busy", "nice"):
        if any(condition in p for p in per):
            fields.append(f"{condition} {median([p.get(condition, float('nan')) for p in per]):.2f} FPS")
    for condition in ("busy1", "busy", "nice"):
        ratios = [p[condition] / p["quiet"] for p in per if condition in p and p.get("quiet")]
        if ratios:
            fields.append(f"{condition}/quiet {median(ratios):.2f} ({', '.join(f'{x:.2f}' for x in ratios)})")
    quiet_vs_prev = [runs[(r, variant)]["quiet"] / runs[(r, "openvino_prev")]["quiet"] for r in rounds
                     if "quiet" in runs.get((r, variant), {}) and runs.get((r, "openvino_prev"), {}).get("quiet")]
    if quiet_vs_prev and variant != "openvino_prev":
        fields.append(f"quiet/openvino_prev {median(quiet_vs_prev):.2f}")
    lines.append(f"{variant:14s} " + "; ".join(fields))
open(sys.argv[2], "w").write("\n".join(lines) + "\n")
print("\n".join(lines))
EOF
