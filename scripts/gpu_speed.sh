#!/usr/bin/env bash
# The GPU speed figures for the README: the published AlexNet HiFT (reference weights) and the
# shipped model, each fused against eager (and against TensorRT's FP16 engines where the tensorrt
# extra imports) in the same run, with the machine in the JSON.
#
#   scripts/gpu_speed.sh [OUT_DIR] [WEIGHTS]          # on a CUDA machine, from the checkout
#   DEVICE=cpu FRAMES=10 REPEATS=1 scripts/gpu_speed.sh /tmp/speed   # a smoke run anywhere
#   TENSORRT=0 scripts/gpu_speed.sh                   # leave TensorRT out (its first engine build takes minutes)
#
# The paper reports 129.87 FPS for HiFT on its GPU; report the FPS with the GPU's name, and the
# ratios, which carry between machines better than the FPS do.
set -euo pipefail
out="${1:-gpu_speed}"
weights="${2:-../shared/reference/official_layout_weights.pth}"
device="${DEVICE:-cuda}"
frames="${FRAMES:-200}"
repeats="${REPEATS:-5}"
mkdir -p "$out"
if [ ! -f "$weights" ]; then
    echo "gpu_speed: no weights at $weights (give the path to official_layout_weights.pth)" >&2
    exit 2
fi
compare=eager
if [ "${TENSORRT:-1}" != 0 ] && [ "$device" != cpu ] && python -c "import tensorrt" 2>/dev/null; then
    compare=eager,tensorrt  # engines built once per GPU and model, then read from $HIFT_CACHE_DIR/tensorrt
else
    echo "gpu_speed: TensorRT not timed (TENSORRT=0, a CPU run, or the tensorrt extra is not installed)" >&2
fi
hift bench --device "$device" --weights "$weights" --backend fused --compare "$compare" --frames "$frames" \
    --repeats "$repeats" --json "$out/alexnet_reference.json"
hift bench --device "$device" --backend fused --compare "$compare" --frames "$frames" --repeats "$repeats" \
    --json "$out/shipped.json"
python - "$out" <<'PY'
import json, sys
from pathlib import Path
for name in ("alexnet_reference", "shipped"):
    result = json.loads((Path(sys.argv[1]) / f"{name}.json").read_text())
    where = result["machine"].get("cuda_device", result["device"]) if result["device"].startswith("cuda") else result["device"]
    ratios = ", ".join(f"/ {other['backend']} = {other['ratio']:.2f}" for other in result.get("compared", []))
    print(f"gpu_speed: {name}: {result['backend']} {result['fps']:.1f} FPS median on {where}, {ratios}")
PY
