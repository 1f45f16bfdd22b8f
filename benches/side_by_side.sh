#!/usr/bin/env bash
# avavla against its PyTorch eager peer (benches/torch_peer.py), one kernel thread each,
# in one run: the policy step of each preset (avavla bench) and the training step of the
# quickstart preset (the trainer's own window step, benches/train_step.toml). Prints the
# ratios (avavla / PyTorch; below 1 is faster). Needs a release build and torch:
#   cargo build --release -p avavla
#   python3 -m venv .venv-torch && .venv-torch/bin/pip install torch
#   benches/side_by_side.sh [PYTHON] [PRESET ...]    (default: .venv-torch/bin/python quickstart small)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${1:-.venv-torch/bin/python}
shift || true
PRESETS=${*:-quickstart small}
BIN=target/release/avavla
WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT
export RAYON_NUM_THREADS=1
for p in $PRESETS; do
  "$BIN" bench --preset "$p" --iters 30 --json > "$WORK/rust_$p.json"
  "$PY" benches/torch_peer.py --preset "$p" --iters 30 --threads 1 --json --train-iters 0 > "$WORK/torch_$p.json"
done
"$BIN" sim demos --suite all --episodes 140 --image-size 32 --out "$WORK/demos" > /dev/null
"$BIN" train --config benches/train_step.toml --data "$WORK/demos" --out "$WORK/train" > /dev/null 2>&1
"$PY" benches/torch_peer.py --preset quickstart --iters 1 --threads 1 --json --train-iters 10 > "$WORK/torch_train.json"
"$PY" - "$WORK" $PRESETS <<'PYEOF'
import json, statistics, sys
work, presets = sys.argv[1], sys.argv[2:]
print("| preset | row | GFLOP/step | avavla ms | PyTorch ms | ratio |")
print("|---|---|---|---|---|---|")
for p in presets:
    rust = json.load(open(f"{work}/rust_{p}.json"))["rows"]
    torch = json.load(open(f"{work}/torch_{p}.json"))["rows"]
    for r, t in zip(rust, torch):
        row = f"AVA, {r['prune_ratio']:.0%} pruned" if r["ava"] else "OFT baseline"
        print(f"| {p} | {row} | {r['gflops_per_step']:.3f} | {r['step_ms_median']:.2f} | "
              f"{t['step_ms_median']:.2f} | {r['step_ms_median'] / t['step_ms_median']:.2f}x |")
rates = [json.loads(l)["steps_per_s"] for l in open(f"{work}/train/metrics.jsonl")][1:]
rust_s = statistics.median(1 / r for r in rates)
t = json.load(open(f"{work}/torch_train.json"))["train"]
print(f"| quickstart | training step (T 6, batch 4, AdamW) | {t['forward_gflops_per_window']:.2f} fwd | "
      f"{1000 * rust_s:.0f} | {1000 * t['step_s_median']:.0f} | {rust_s / t['step_s_median']:.2f}x |")
PYEOF
