#!/usr/bin/env bash
# The GPU checks of issue 34, as one command on a machine with an NVIDIA GPU (written for
# an H100, 80 GB), its driver, the CUDA toolkit's nvcc (or tools/check-cuda.sh's wheels on
# PATH) and torch with CUDA for the PyTorch peer:
#
#   benches/gpu.sh [PYTHON]      (default .venv-torch/bin/python; env: GPU=cuda:0, OUT=dir)
#
# NOT RUN YET: this project has had no GPU, so every step below is the check as it should
# run, never a result. It builds first (cargo, minutes on a fresh machine: candle's
# kernels are compiled for CUDA_COMPUTE_CAP), then:
#   1. the golden-fixture tests on the GPU, in f32 and in bf16: the OpenVLA-OFT
#      reference's actions (crates/avavla-model/tests/oft_checkpoint.rs, f32 within 2e-5,
#      bf16 within its BF16_TOLERANCE) and the AVA-VLA generator's episode
#      (ava_checkpoint.rs, f32 within 1e-4, bf16 within its BF16_TOLERANCE),
#      AVAVLA_TEST_DEVICE=$GPU; the same tests pass on the CPU (cargo test), so a GPU
#      failure is the GPU path's; also backends.rs (the CPU kernels against candle's forms,
#      bf16 and f16 against f32), on the CPU;
#   2. 50 training steps of the `small` preset on the GPU from the simulator's demos
#      (benches/gpu_train_small.toml): fails unless the loss falls (the mean of the last
#      10 logged losses below that of the first 10) and every loss is finite;
#   3. the policy step at the `openvla-oft-7b` shape on random weights (`avavla bench`: AVA
#      on at prune 0 / 0.5 / 0.7 / 0.9, and OFT) in f32 and in bf16 (`--dtype`), beside
#      PyTorch eager on the same GPU (benches/torch_peer.py at that shape, in f32 and in
#      bf16), with each run's GPU memory peak and each row's share of the GPU's dense bf16
#      peak (PEAK_TFLOPS, H100 SXM: 989). avavla builds its random 7B weights on the CPU
#      (one thread draws 7.6 G values per model, two models per run): expect about a
#      minute of that per run before the first step.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${1:-.venv-torch/bin/python}
GPU=${GPU:-cuda:0}
PEAK_TFLOPS=${PEAK_TFLOPS:-989}
OUT=${OUT:-$(mktemp -d)}
export CUDA_COMPUTE_CAP=${CUDA_COMPUTE_CAP:-90}
echo "results in $OUT"
nvidia-smi --query-gpu=name,memory.total,driver_version --format=csv,noheader

cargo build --release -p avavla --features cuda
BIN=target/release/avavla

echo "== 1. golden fixtures on $GPU (f32 and bf16)"
AVAVLA_TEST_DEVICE=$GPU cargo test --release -p avavla-model --features cuda \
  --test oft_checkpoint --test ava_checkpoint --test backends -- --nocapture 2>&1 \
  | grep -E "worst difference|test result|FAILED|panicked"

echo "== 2. 50 training steps of the small preset on $GPU"
"$BIN" sim demos --suite all --episodes 100 --image-size 64 --out "$OUT/demos"
"$BIN" train --config benches/gpu_train_small.toml --data "$OUT/demos" --out "$OUT/train" \
  --device "$GPU"
"$PY" - "$OUT/train/metrics.jsonl" <<'PYEOF'
import json, math, sys
losses = [json.loads(line)["loss"] for line in open(sys.argv[1])]
assert len(losses) >= 20, f"{len(losses)} logged steps, expected 50"
assert all(math.isfinite(x) for x in losses), f"a loss is not finite: {losses}"
first, last = sum(losses[:10]) / 10, sum(losses[-10:]) / 10
print(f"loss: first 10 steps {first:.4f}, last 10 {last:.4f}")
assert last < first, "the loss did not fall"
PYEOF

echo "== 3. the openvla-oft-7b policy step on $GPU"
for dtype in f32 bf16; do
  nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits -lms 200 \
    > "$OUT/memory_$dtype.csv" &
  SAMPLER=$!
  "$BIN" bench --preset openvla-oft-7b --device "$GPU" --dtype "$dtype" --iters 10 --json \
    > "$OUT/avavla_$dtype.json"
  kill "$SAMPLER"
done
for dtype in f32 bf16; do
  "$PY" benches/torch_peer.py --preset openvla-oft-7b --device "$GPU" --dtype "$dtype" \
    --iters 10 --train-iters 0 --json > "$OUT/torch_$dtype.json"
done
"$PY" - "$OUT" "$PEAK_TFLOPS" <<'PYEOF'
import json, sys
out, peak = sys.argv[1], float(sys.argv[2]) * 1e3
dtypes = ("f32", "bf16")
rust = {d: json.load(open(f"{out}/avavla_{d}.json")) for d in dtypes}
torch = {d: json.load(open(f"{out}/torch_{d}.json")) for d in dtypes}
for d in dtypes:
    used = [int(x) for x in open(f"{out}/memory_{d}.csv").read().split()]
    print(f"avavla {d}: GPU memory peak {max(used) / 1024:.1f} GiB (nvidia-smi, every 200 ms)")
    print(f"PyTorch {d}: peak allocated {torch[d]['gpu_peak_memory_gb']:.1f} GB")
print("| ava | prune | avavla f32 ms | avavla bf16 ms | % of bf16 peak "
      "| PyTorch f32 ms | PyTorch bf16 ms | % of bf16 peak |")
print("|---|---|---|---|---|---|---|---|")
rows = zip(rust["f32"]["rows"], rust["bf16"]["rows"], torch["f32"]["rows"], torch["bf16"]["rows"])
for rf, rb, tf, tb in rows:
    for r in (rb, tf, tb):
        assert (r["ava"], r["prune_ratio"]) == (rf["ava"], rf["prune_ratio"])
        assert abs(r["gflops_per_step"] - rf["gflops_per_step"]) < 1e-3 * rf["gflops_per_step"]
    print(f"| {rf['ava']} | {rf['prune_ratio']:.1f} | {rf['step_ms_median']:.1f} "
          f"| {rb['step_ms_median']:.1f} | {100 * rb['achieved_gflops'] / peak:.1f} "
          f"| {tf['step_ms_median']:.1f} | {tb['step_ms_median']:.1f} "
          f"| {100 * tb['achieved_gflops'] / peak:.1f} |")
PYEOF
