#!/usr/bin/env bash
# The GPU rows of benchmarks/README.md and of docs/speed.md in one run, for a machine with a CUDA GPU (and
# this project installed: pip install -e ".[dev]", which includes the deploy extra). Tables go to stdout and to $OUT
# (default benchmarks/out/, gitignored).
#
#   bash benchmarks/gpu.sh                    # 125 x 8 inference, training throughput and input, time to map,
#                                             # runtimes on the trained map
#   DEVICE=cpu SMALL=1 bash benchmarks/gpu.sh # smoke test of the script itself on a CPU (tiny sizes)
#
# Without data/synthetic the training benchmarks generate a small random-texture scene of their own; the time-to-map
# benchmark generates and prepares the synthetic scene first (not timed). The runtimes table runs every row on the
# machine's CPU cores (eager PyTorch included, so its ratios compare like with like); the maps train on $DEVICE.
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=${OUT:-benchmarks/out}
DEVICE=${DEVICE:-cuda}
mkdir -p "$OUT"
export PYTHONPATH="$PWD/src${PYTHONPATH:+:$PYTHONPATH}"   # this checkout's code, as src/train.py runs it
if [[ "$DEVICE" == cuda* ]]; then
  nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv | tee "$OUT/gpu.csv"
  trainer=gpu
else
  trainer=cpu
fi
if [[ "${SMALL:-0}" == 1 ]]; then
  inference=(--members 2 --landmarks 20 --width 128 --height 96 --repeats 1)
  training=(--steps 2 --warmup 1 --batch-size 1 --patch-size 32 --landmarks 10 --images 4 --size 320x180)
  training_input=(--runs 1 --batches 1 --batch-size 1 --images 4 --size 320x180)
  mapping=(--ensemble 20x2 --override scene=synthetic_tiny --override trainer.max_epochs=1
           --override data.patch_size=32 --override data.num_workers=0 --override data.val_max_images=1)
  runtimes=(--rounds 1 --timing-images 2)
else
  inference=(--repeats 5)
  training=(--steps 20 --warmup 3 --num-workers 4 --threads 4)
  training_input=(--runs 3)
  mapping=(--ensemble 20x3)   # the quick ensemble sweep's 20 x 3, default recipe against the shared backbone
  runtimes=(--rounds 5)
fi
python benchmarks/bench_inference.py --random --device "$DEVICE" "${inference[@]}" | tee "$OUT/inference.md"
python benchmarks/bench_training.py --device "$DEVICE" "${training[@]}" | tee "$OUT/training.md"
python benchmarks/bench_training_input.py --device "$DEVICE" "${training_input[@]}" | tee "$OUT/training_input.md"
python benchmarks/bench_mapping.py "${mapping[@]}" --override trainer=$trainer --out "$OUT/mapping" \
  | tee "$OUT/mapping.md"
# the runtimes side by side on the map just trained (its independent members)
ensemble=$(ls -dt "$OUT"/mapping/*/models/*/sldstar-*/ | head -1)
python benchmarks/bench_inference.py --ensemble "$ensemble" "${runtimes[@]}" | tee "$OUT/runtimes.md"
echo "tables written to $OUT/"
