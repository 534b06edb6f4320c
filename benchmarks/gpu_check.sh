#!/usr/bin/env bash
# The GPU checks, in one short run on a machine with a CUDA device (about 3-4 minutes):
#   1. the CUDA-graph test (captured graphs == eager ops == the CPU's fast path);
#   2. the actor's CUDA-graph latency at 16/32 and 64/64 (benchmarks/gpu_check.py);
#   3. the learner's cycle at 64/64, ensemble 5, on the GPU (benchmarks/learner_cycle.py --device cuda).
# Results (JSON and the logs) go under $OUT (default: ./gpu-check-out). Run from the repository root:
#   OUT=/some/dir bash benchmarks/gpu_check.sh
# Where po4ao is not installed (a bare GPU machine with torch), the package is put on PYTHONPATH
# through a folder of links that lays it out as pyproject's package-dir does; pure-Python
# dependencies missing there (tomli_w) may travel in .venv/lib/python3.*/site-packages.
set -u
cd "$(dirname "$0")/.."
OUT=${OUT:-$PWD/gpu-check-out}
mkdir -p "$OUT"
PY=${PYTHON:-python3}
REPO=$PWD
RUN_IN=$REPO  # pytest's cwd (first on its sys.path)
if ! "$PY" -c "import po4ao.actor.cuda_graph" 2>/dev/null; then
  SHIM=$(mktemp -d)
  mkdir "$SHIM/po4ao"
  cp po4ao/__init__.py "$SHIM/po4ao/"
  for d in common plant actor learner analysis compose; do ln -s "$PWD/$d" "$SHIM/po4ao/$d"; done
  EXTRA=$(ls -d "$PWD"/.venv/lib/python3.*/site-packages 2>/dev/null | head -1)
  export PYTHONPATH="$SHIM${EXTRA:+:$EXTRA}${PYTHONPATH:+:$PYTHONPATH}"
  RUN_IN=$SHIM  # not the repository root, whose po4ao/ would hide the links
fi
nvidia-smi --query-gpu=name,memory.total,driver_version,clocks.sm --format=csv > "$OUT/gpu.txt" 2>&1
"$PY" -c "import torch; print(torch.__version__, torch.cuda.is_available())" | tee -a "$OUT/gpu.txt"
(cd "$RUN_IN" && timeout 120 "$PY" -m pytest -q -p no:cacheprovider --noconftest -rs "$REPO/tests/unit/test_cuda_policy.py") \
  > "$OUT/test_cuda_policy.txt" 2>&1
echo "test_cuda_policy rc $?"; tail -3 "$OUT/test_cuda_policy.txt"
timeout 150 "$PY" benchmarks/gpu_check.py --frames 3000 --json "$OUT/actor_cuda.json" 2>&1 | tee "$OUT/actor_cuda.txt"
echo "gpu_check rc ${PIPESTATUS[0]}"
(cd benchmarks && timeout 200 "$PY" learner_cycle.py --device cuda --history 64 --filters 64 --ensemble 5 \
  --precision fp32 --cycles 3 --cpu -1 --json "$OUT/learner_cycle_cuda.json") > "$OUT/learner_cycle_cuda.txt" 2>&1
echo "learner_cycle rc $?"; tail -15 "$OUT/learner_cycle_cuda.txt"
