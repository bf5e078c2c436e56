#!/usr/bin/env bash
# The CUDA path, checked on one GPU machine in one short run (under 8 minutes on an H100), printing JSON:
#   1. installs the packages the GPU image may lack, PyAV and pycolmap, from the wheels in $WHEELS (default
#      .gpu_wheels/, made with `make gpu-wheels` on a machine with the package index; nothing is resolved or
#      downloaded); dynadepth itself runs from this tree (PYTHONPATH=src), not installed;
#   2. runs the test suite's CUDA-marked tests (CPU against CUDA: one window's losses and gradients, a short
#      run, GMFlow's flow);
#   3. times GMFlow on the GPU (benchmarks/bench_flow.py, cost only) when its weights lie in shared/models;
#   4. times the demo's method run (room, 48 frames 128x224, fast preset, GT cameras and flow) and the 60-frame
#      224x384 clip from its mp4 through every stage (benchmarks/bench_clip.py), on the GPU.
# DEVICE=cpu runs every step of it on a machine without a GPU (the CUDA tests with the CPU in CUDA's place,
# the runs on the CPU, 12 frames and the smoke preset), so that the script is known to work before a GPU is
# there; its figures are not the GPU's.
# Usage: [DEVICE=cpu] bash benchmarks/gpu_check.sh [OUT_DIR]   (results in OUT_DIR/gpu_check.json, default $OUT
# or ./gpu_check)
set -uo pipefail
cd "$(dirname "$0")/.."
out="${1:-${OUT:-gpu_check}}"
mkdir -p "$out"
python="${PYTHON:-python3}"
wheels="${WHEELS:-.gpu_wheels}"
log="$out/gpu_check.log"
exec > >(tee -a "$log") 2>&1

nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader || true
"$python" - <<'PY'
import torch
print("torch", torch.__version__, "cuda", torch.version.cuda, "available", torch.cuda.is_available())
PY
if [ -d "$wheels" ]; then
  for package in av pycolmap; do
    "$python" -c "import $package" 2>/dev/null || "$python" -m pip install --quiet --no-index --no-deps \
      --find-links "$wheels" "$package" || echo "could not install $package from $wheels"
  done
fi
have() { "$python" -c "import $1" 2>/dev/null; }
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}"
export DYNADEPTH_CACHE_DIR="$out/cache"
device="${DEVICE:-cuda}"
export DYNADEPTH_TEST_DEVICE="$device"  # tests/test_cuda.py compares the CPU with this device
frames=48 preset=fast clip_frames=60 clip_size=224x384
if [ "$device" = cpu ]; then frames=12 preset=smoke clip_frames=12 clip_size=64x96; fi

start=$(date +%s)
"$python" -m pytest -q -m cuda tests/test_cuda.py -p no:cacheprovider | tee "$out/cuda_tests.txt"
tests_rc=${PIPESTATUS[0]}
tests_s=$(( $(date +%s) - start ))

gmflow="${GMFLOW:-../shared/models/gmflow-with-refine.pkl}"
if [ -f "$gmflow" ]; then
  "$python" benchmarks/bench_flow.py --skip synthetic real --device "$device" --estimators dis "gmflow:$gmflow" \
    --json "$out/flow_cost.json" | tail -8
fi

work="$out/work"
demo_rc=127 demo_s=0 clip_rc=127
if have av; then  # the synthetic scene's folder includes its video.mp4
  start=$(date +%s)
  "$python" -m dynadepth.cli synth room -o "$work/room" --frames "$frames" --size 128x224
  "$python" -m dynadepth.cli run "$work/room" -o "$work/ws_room" --preset "$preset" --fresh --set "device=$device" \
    | tee "$out/demo_run.txt"
  demo_rc=${PIPESTATUS[0]}
  demo_s=$(( $(date +%s) - start ))
else
  echo "skipped the demo's method run: PyAV missing (put its wheel in $wheels: make gpu-wheels)"
fi
if have av && have pycolmap; then
  "$python" benchmarks/bench_clip.py --workdir "$work/clip" --frames "$clip_frames" --size "$clip_size" \
    --preset "$preset" --device "$device" --json "$out/clip.json" | tee "$out/clip.txt"
  clip_rc=${PIPESTATUS[0]}
else
  echo "skipped the 60-frame clip: PyAV and pycolmap are needed (make gpu-wheels)"
fi

"$python" - "$out" "$device" "$tests_rc" "$tests_s" "$demo_rc" "$demo_s" "$clip_rc" <<'PY'
import json, sys
from pathlib import Path

from dynadepth.runtime import machine_info

out, device, (tests_rc, tests_s, demo_rc, demo_s, clip_rc) = sys.argv[1], sys.argv[2], map(int, sys.argv[3:])
root = Path(out)
metrics = root / "work" / "ws_room" / "metrics.json"
demo = json.loads(metrics.read_text()) if metrics.is_file() else {}
clip = json.loads((root / "clip.json").read_text()) if (root / "clip.json").is_file() else {}
result = {"benchmark": "gpu_check", "device": device, "machine": machine_info(device),
          "cuda_tests": {"exit_code": tests_rc, "seconds": tests_s},
          "demo_method_run": {"exit_code": demo_rc, "seconds_with_render": demo_s, "run_seconds": demo.get("seconds"),
                              "final": demo.get("final"), "precision": demo.get("precision")},
          "clip_60_frames": {"exit_code": clip_rc, "seconds": clip.get("seconds"),
                             "stage_seconds": clip.get("stage_seconds"), "target_s": 120,
                             # the target is the GPU's, for 60 frames at 224x384: not what DEVICE=cpu runs
                             "meets_target": (clip.get("seconds") is not None and clip["seconds"] <= 120)
                             if device.startswith("cuda") else None}}
text = json.dumps(result, indent=2)
print(text)
(root / "gpu_check.json").write_text(text + "\n")
PY
