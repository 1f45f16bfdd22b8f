#!/usr/bin/env bash
# avavla against its PyTorch eager peer (benches/torch_peer.py), one kernel thread each,
# in one run: the policy step of each preset (avavla bench), the same step for a batch of
# 8 episodes (the server's dynamic batch; reported as episode-steps per second on one
# core), and the training step of the
# quickstart and small presets (the trainer's own window step, benches/train_step.toml and
# train_step_small.toml), with each side's peak RSS. Prints the ratios (avavla / PyTorch;
# below 1 is faster). Needs a release build and torch:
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
  "$BIN" bench --preset "$p" --iters 10 --batch 8 --json > "$WORK/rust_batch_$p.json"
  "$PY" benches/torch_peer.py --preset "$p" --iters 10 --threads 1 --json --train-iters 0 \
    --policy-batch 8 > "$WORK/torch_batch_$p.json"
done
# Training rows: (preset, image size, avavla config, PyTorch optimiser steps). Each avavla
# run is its own process, so its peak RSS (ru_maxrss, read by the Python driver below) is
# the training's alone.
TRAIN_ROWS="quickstart:32:train_step.toml:10 small:64:train_step_small.toml:4"
for row in $TRAIN_ROWS; do
  IFS=: read -r p size config iters <<< "$row"
  "$BIN" sim demos --suite all --episodes 140 --image-size "$size" --out "$WORK/demos_$p" > /dev/null
  "$PY" -c 'import resource, subprocess, sys
subprocess.run(sys.argv[2:], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
open(sys.argv[1], "w").write(str(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024))' \
    "$WORK/rss_$p" "$BIN" train --config "benches/$config" --data "$WORK/demos_$p" --out "$WORK/train_$p"
  "$PY" benches/torch_peer.py --preset "$p" --train-preset "$p" --iters 1 --threads 1 --json \
    --train-iters "$iters" > "$WORK/torch_train_$p.json"
done
"$PY" - "$WORK" $PRESETS <<'PYEOF'
import json, statistics, sys
work, presets = sys.argv[1], sys.argv[2:]
def pairs(kind):
    """(preset, row name, avavla row, PyTorch row, avavla ms, PyTorch ms) of every row."""
    for p in presets:
        rust = json.load(open(f"{work}/rust{kind}_{p}.json"))["rows"]
        torch = json.load(open(f"{work}/torch{kind}_{p}.json"))["rows"]
        for r, t in zip(rust, torch):
            row = f"AVA, {r['prune_ratio']:.0%} pruned" if r["ava"] else "OFT baseline"
            yield p, row, r, t, r["step_ms_median"], t["step_ms_median"]
print("| preset | row | GFLOP/step | avavla ms | PyTorch ms | ratio |")
print("|---|---|---|---|---|---|")
for p, row, r, t, rm, tm in pairs(""):
    print(f"| {p} | {row} | {r['gflops_per_step']:.3f} | {rm:.2f} | {tm:.2f} | {rm / tm:.2f}x |")
print()
print("| preset | batch of 8 episodes | avavla ms | PyTorch ms | ratio | avavla episode-steps/s per core | PyTorch |")
print("|---|---|---|---|---|---|---|")
for p, row, r, t, rm, tm in pairs("_batch"):
    print(f"| {p} | {row} | {rm:.1f} | {tm:.1f} | {rm / tm:.2f}x | "
          f"{1000 * r['batch'] / rm:.0f} | {1000 * t['batch'] / tm:.0f} |")
print()
print("| preset | training step (T 6, batch 4, AdamW) | GFLOP fwd | avavla ms | PyTorch ms | ratio | avavla peak RSS MB | PyTorch peak RSS MB |")
print("|---|---|---|---|---|---|---|---|")
for p in ["quickstart", "small"]:
    rates = [json.loads(l)["steps_per_s"] for l in open(f"{work}/train_{p}/metrics.jsonl")][1:]
    rust_s = statistics.median(1 / r for r in rates)
    rss = float(open(f"{work}/rss_{p}").read())
    t = json.load(open(f"{work}/torch_train_{p}.json"))["train"]
    print(f"| {p} | window step | {t['forward_gflops_per_window']:.2f} | {1000 * rust_s:.0f} | "
          f"{1000 * t['step_s_median']:.0f} | {rust_s / t['step_s_median']:.2f}x | {rss:.0f} | "
          f"{t['peak_rss_mb']:.0f} |")
PYEOF
