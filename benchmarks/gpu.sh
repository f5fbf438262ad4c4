#!/usr/bin/env bash
# The GPU rows of the README's "Speed" section in one run, for a machine with a CUDA GPU (and this project
# installed: pip install -e ".[dev]"). Tables go to stdout and to $OUT (default benchmarks/out/, gitignored).
#
#   bash benchmarks/gpu.sh                    # 125 x 8 inference, training throughput, training input
#   DEVICE=cpu SMALL=1 bash benchmarks/gpu.sh # smoke test of the script itself on a CPU (tiny sizes)
#
# Without data/synthetic the training benchmarks generate a small random-texture scene of their own.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-benchmarks/out}
DEVICE=${DEVICE:-cuda}
mkdir -p "$OUT"
if [[ "$DEVICE" == cuda* ]]; then
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.csv"
fi
if [[ "${SMALL:-0}" == 1 ]]; then
  inference=(--members 2 --landmarks 20 --width 128 --height 96 --repeats 1)
  training=(--steps 2 --warmup 1 --batch-size 1 --patch-size 32 --landmarks 10 --images 4 --size 320x180)
  training_input=(--runs 1 --batches 1 --batch-size 1 --images 4 --size 320x180)
else
  inference=(--repeats 5)
  training=(--steps 20 --warmup 3 --num-workers 4 --threads 4)
  training_input=(--runs 3)
fi
python benchmarks/bench_inference.py --device "$DEVICE" "${inference[@]}" | tee "$OUT/inference.md"
python benchmarks/bench_training.py --device "$DEVICE" "${training[@]}" | tee "$OUT/training.md"
python benchmarks/bench_training_input.py --device "$DEVICE" "${training_input[@]}" | tee "$OUT/training_input.md"
echo "tables written to $OUT/"
