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
#   1. the golden-fixture tests on the GPU in f32: the OpenVLA-OFT reference's actions
#      (crates/avavla-model/tests/oft_checkpoint.rs, within 2e-5) and the AVA-VLA
#      generator's episode (ava_checkpoint.rs, within 1e-4), AVAVLA_TEST_DEVICE=$GPU;
#      also the CPU-kernels-against-candle-forms tests (backends.rs), on the CPU;
#   2. 50 training steps of the `small` preset on the GPU from the simulator's demos
#      (benches/gpu_train_small.toml): fails unless the loss falls (the mean of the last
#      10 logged losses below that of the first 10) and every loss is finite;
#   3. the policy step at the `openvla-oft-7b` shape on random weights (`avavla bench`: AVA
#      on at prune 0 / 0.5 / 0.7 / 0.9, and OFT), beside PyTorch eager on the same GPU
#      (benches/torch_peer.py at that shape, in f32 and in bf16), with the GPU's peak
#      memory and each row's share of the GPU's dense bf16 peak (PEAK_TFLOPS, H100 SXM:
#      989).
# avavla runs f32 only (no `--dtype` yet, docs/performance.md): its rows are f32, and
# the bf16 golden tests of the issue are not part of this script until it has bf16.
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

echo "== 1. golden fixtures on $GPU (f32)"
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
nvidia-smi --query-gpu=memory.used --format=csv,noheader,nounits -lms 200 > "$OUT/memory.csv" &
SAMPLER=$!
"$BIN" bench --preset openvla-oft-7b --device "$GPU" --iters 10 --json > "$OUT/avavla.json"
kill "$SAMPLER"
for dtype in f32 bf16; do
  "$PY" benches/torch_peer.py --preset openvla-oft-7b --device "$GPU" --dtype "$dtype" \
    --iters 10 --train-iters 0 --json > "$OUT/torch_$dtype.json"
done
"$PY" - "$OUT" "$PEAK_TFLOPS" <<'PYEOF'
import json, sys
out, peak = sys.argv[1], float(sys.argv[2]) * 1e3
rust = json.load(open(f"{out}/avavla.json"))
torch = {d: json.load(open(f"{out}/torch_{d}.json")) for d in ("f32", "bf16")}
used = [int(x) for x in open(f"{out}/memory.csv").read().split()]
print(f"avavla f32: GPU memory peak {max(used) / 1024:.1f} GiB (nvidia-smi, every 200 ms)")
for d, t in torch.items():
    print(f"PyTorch {d}: peak allocated {t['gpu_peak_memory_gb']:.1f} GB")
print(f"| ava | prune | avavla f32 ms | % of bf16 peak | PyTorch f32 ms | PyTorch bf16 ms | % of bf16 peak |")
print("|---|---|---|---|---|---|---|")
for r, tf, tb in zip(rust["rows"], torch["f32"]["rows"], torch["bf16"]["rows"]):
    assert (r["ava"], r["prune_ratio"]) == (tf["ava"], tf["prune_ratio"])
    assert abs(r["gflops_per_step"] - tf["gflops_per_step"]) < 1e-3 * r["gflops_per_step"]
    print(f"| {r['ava']} | {r['prune_ratio']:.1f} | {r['step_ms_median']:.1f} "
          f"| {100 * r['achieved_gflops'] / peak:.1f} | {tf['step_ms_median']:.1f} "
          f"| {tb['step_ms_median']:.1f} | {100 * tb['achieved_gflops'] / peak:.1f} |")
PYEOF
