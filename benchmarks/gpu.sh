#!/usr/bin/env bash
# One command on a GPU machine (under 5 minutes): install the CUDA build of jax and mpsjax in a fresh venv, then
# run the size sweep of benchmarks/run.py in float64 and float32. Results: ${OUT:-benchmarks/results/gpu}/{float64,float32}/.
#   bash benchmarks/gpu.sh                      # from the repository root
#   WHEELS=/path/to/wheels bash benchmarks/gpu.sh   # offline machine: pip --find-links there, no index
#   SIZES=10000,50000,200000,1000000 bash benchmarks/gpu.sh
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-benchmarks/results/gpu}
SIZES=${SIZES:-10000,50000,200000,1000000}
VENV=${VENV:-.venv-gpu}
PIP_ARGS=()
if [[ -n "${WHEELS:-}" ]]; then PIP_ARGS=(--no-index --find-links "$WHEELS"); fi
python3 -m venv "$VENV"
"$VENV/bin/pip" install -q "${PIP_ARGS[@]}" "jax[cuda12]==0.10.2" -e .
"$VENV/bin/python" - <<'PY'
import jax
devs = jax.devices()
print("devices:", devs)
if devs[0].platform != "gpu":
    raise SystemExit("no GPU visible to jax: check the CUDA driver (nvidia-smi) and the jax[cuda12] install")
PY
mkdir -p "$OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/card.txt" || true
"$VENV/bin/python" benchmarks/run.py --out "$OUT/float64" --sizes "$SIZES" --warm 5
"$VENV/bin/python" benchmarks/run.py --out "$OUT/float32" --sizes "$SIZES" --warm 5 \
    --set precision=float32 --set pressure.tolerance=1e-5
echo "wrote $OUT/float64/benchmark.md and $OUT/float32/benchmark.md"
