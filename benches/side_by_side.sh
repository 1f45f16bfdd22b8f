#!/usr/bin/env bash
# avavla against its PyTorch eager peer (benches/torch_peer.py), one kernel thread each:
# the policy step of each preset (avavla bench), the same step for a batch of 8 episodes
# (the server's dynamic batch; reported as episode-steps per second on one core), and the
# training step of the quickstart and small presets (the trainer's own window step,
# benches/train_step.toml and train_step_small.toml), with each side's peak RSS.
#
# The two sides take turns: ROUNDS rounds (default 3), each running every row on avavla
# and then on PyTorch, and every ratio printed is the median of the rounds' ratios with
# their range (shared CPUs drift by tens of percent from one minute to the next, so only
# measurements taken side by side compare). Ratio = avavla / PyTorch; below 1 is faster.
# Needs a release build and torch:
#   cargo build --release -p avavla
#   python3 -m venv .venv-torch && .venv-torch/bin/pip install torch
#   [ROUNDS=3] benches/side_by_side.sh [PYTHON] [PRESET ...]    (default: .venv-torch/bin/python quickstart small)
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${1:-.venv-torch/bin/python}
shift || true
PRESETS=${*:-quickstart small}
BIN=target/release/avavla
WORK=$(mktemp -d)
trap 'rm -rf "$WORK"' EXIT
export RAYON_NUM_THREADS=1
ROUNDS=${ROUNDS:-3}
# Training rows: (preset, image size, avavla config, PyTorch optimiser steps).
TRAIN_ROWS="quickstart:32:train_step.toml:10 small:64:train_step_small.toml:4"
for row in $TRAIN_ROWS; do
  IFS=: read -r p size config iters <<< "$row"
  "$BIN" sim demos --suite all --episodes 140 --image-size "$size" --out "$WORK/demos_$p" > /dev/null
done
for r in $(seq 1 "$ROUNDS"); do
  for p in $PRESETS; do
    "$BIN" bench --preset "$p" --iters 30 --json > "$WORK/rust_${p}_$r.json"
    "$PY" benches/torch_peer.py --preset "$p" --iters 30 --threads 1 --json --train-iters 0 \
      > "$WORK/torch_${p}_$r.json"
    "$BIN" bench --preset "$p" --iters 10 --batch 8 --json > "$WORK/rust_batch_${p}_$r.json"
    "$PY" benches/torch_peer.py --preset "$p" --iters 10 --threads 1 --json --train-iters 0 \
      --policy-batch 8 > "$WORK/torch_batch_${p}_$r.json"
  done
  for row in $TRAIN_ROWS; do
    IFS=: read -r p size config iters <<< "$row"
    # Each avavla run is its own process, so its peak RSS (ru_maxrss, read by this Python
    # driver) is the training's alone.
    "$PY" -c 'import resource, subprocess, sys
subprocess.run(sys.argv[2:], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
open(sys.argv[1], "w").write(str(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss / 1024))' \
      "$WORK/rss_${p}_$r" "$BIN" train --config "benches/$config" --data "$WORK/demos_$p" \
      --out "$WORK/train_${p}_$r"
    "$PY" benches/torch_peer.py --preset "$p" --train-preset "$p" --iters 1 --threads 1 --json \
      --train-iters "$iters" > "$WORK/torch_train_${p}_$r.json"
  done
done
"$PY" - "$WORK" "$ROUNDS" $PRESETS <<'PYEOF'
import json, statistics, sys
work, rounds, presets = sys.argv[1], range(1, int(sys.argv[2]) + 1), sys.argv[3:]
med = statistics.median

def ratio(pairs):
    """'median [lowest-highest]' of the per-round ratios of (avavla, PyTorch) pairs."""
    rs = sorted(a / b for a, b in pairs)
    return f"{med(rs):.2f}x [{rs[0]:.2f}-{rs[-1]:.2f}]"

def rows(kind, p):
    """Per row of `avavla bench`: (name, avavla rows of each round, PyTorch rows)."""
    rust = [json.load(open(f"{work}/rust{kind}_{p}_{r}.json"))["rows"] for r in rounds]
    torch = [json.load(open(f"{work}/torch{kind}_{p}_{r}.json"))["rows"] for r in rounds]
    for i, row in enumerate(rust[0]):
        name = f"AVA, {row['prune_ratio']:.0%} pruned" if row["ava"] else "OFT baseline"
        yield name, [x[i] for x in rust], [x[i] for x in torch]

ms = lambda rows_: [x["step_ms_median"] for x in rows_]
print(f"Median of {len(rounds)} interleaved rounds; [range of the rounds' ratios].")
print()
print("| preset | row | GFLOP/step | avavla ms | PyTorch ms | ratio |")
print("|---|---|---|---|---|---|")
for p in presets:
    for name, rust, torch in rows("", p):
        print(f"| {p} | {name} | {rust[0]['gflops_per_step']:.3f} | {med(ms(rust)):.2f} | "
              f"{med(ms(torch)):.2f} | {ratio(zip(ms(rust), ms(torch)))} |")
print()
for kind, label in [("", "one episode"), ("_batch", "batch of 8")]:
    for p in presets:
        sides = [[json.load(open(f"{work}/{side}{kind}_{p}_{r}.json"))["ava_over_oft"] for r in rounds]
                 for side in ("rust", "torch")]
        print(f"AVA over OFT, {p}, {label} (the rows taking turns in one process; median "
              f"[range] of the rounds): avavla {med(sides[0]):.3f}x [{min(sides[0]):.3f}-"
              f"{max(sides[0]):.3f}], PyTorch {med(sides[1]):.3f}x [{min(sides[1]):.3f}-"
              f"{max(sides[1]):.3f}]")
print()
print("| preset | batch of 8 episodes | avavla ms | PyTorch ms | ratio | avavla episode-steps/s per core | PyTorch |")
print("|---|---|---|---|---|---|---|")
for p in presets:
    for name, rust, torch in rows("_batch", p):
        rm, tm = med(ms(rust)), med(ms(torch))
        print(f"| {p} | {name} | {rm:.1f} | {tm:.1f} | {ratio(zip(ms(rust), ms(torch)))} | "
              f"{1000 * rust[0]['batch'] / rm:.0f} | {1000 * torch[0]['batch'] / tm:.0f} |")
print()
print("| preset | training step (T 6, batch 4, AdamW) | GFLOP fwd | avavla ms | PyTorch ms | ratio | avavla peak RSS MB | PyTorch peak RSS MB |")
print("|---|---|---|---|---|---|---|---|")
for p in ["quickstart", "small"]:
    rust_s, torch_s, rss, torch_rss = [], [], [], []
    for r in rounds:
        rates = [json.loads(l)["steps_per_s"] for l in open(f"{work}/train_{p}_{r}/metrics.jsonl")]
        rust_s.append(med(1 / x for x in rates[1:]))
        rss.append(float(open(f"{work}/rss_{p}_{r}").read()))
        t = json.load(open(f"{work}/torch_train_{p}_{r}.json"))["train"]
        torch_s.append(t["step_s_median"])
        torch_rss.append(t["peak_rss_mb"])
    print(f"| {p} | window step | {t['forward_gflops_per_window']:.2f} | {1000 * med(rust_s):.0f} | "
          f"{1000 * med(torch_s):.0f} | {ratio(zip(rust_s, torch_s))} | {max(rss):.0f} | "
          f"{max(torch_rss):.0f} |")
PYEOF
