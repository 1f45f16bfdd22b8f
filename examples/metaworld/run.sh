#!/usr/bin/env bash
# The whole Meta-World example: record the experts -> train the OFT baseline and full AVA-VLA
# -> serve each and evaluate it on held-out seeds. Prints the wall-clock time of every stage
# and writes it to $OUT/timings.tsv; results: $OUT/eval_<variant>.json, $OUT/summary.md.
#
#   examples/metaworld/run.sh            # the real run (defaults below)
#   examples/metaworld/run.sh --smoke    # 2 tasks x 3 episodes, 20 training steps, 2 eval episodes
#
# Parameters (environment variables; flags --smoke, --out DIR, --avavla BIN override them):
#   AVAVLA          avavla binary        (default: `avavla` on PATH, else <repo>/target/release/avavla)
#   OUT             output folder        (default: examples/metaworld/out/run, or out/smoke)
#   TASKS           mt10 | comma list    (mt10)
#   EPISODES        expert episodes kept per task (50)
#   IMAGE_SIZE      camera side, px      (64; also the model's image_size)
#   CAMERAS         comma list of mwcommon.CAMERAS names, recorded, trained on and served
#                   (corner,gripper_pov)
#   STEPS           training steps, both variants (the configs': 4000)
#   VARIANTS        which configs        ("oft full": train_oft.toml, train_full.toml)
#   EVAL_EPISODES   evaluation episodes per task (20)
#   REPLAN          actions of each chunk executed before the next query (0: all)
#   MAX_STEPS       step limit of an evaluation episode (500)
#   PORT            serve port           (8000)
#   THREADS         RAYON_NUM_THREADS for train and serve (unset: all cores)
#   FORCE=1         redo stages whose output exists (else the dataset and trained models are reused)
set -euo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
REPO="$(cd "$HERE/../.." && pwd)"
SMOKE=0
while (($#)); do
    case "$1" in
        --smoke) SMOKE=1 ;;
        --out) OUT="$2"; shift ;;
        --avavla) AVAVLA="$2"; shift ;;
        -h|--help) sed -n '2,24p' "$0"; exit 0 ;;
        *) echo "unknown argument $1 (see --help)" >&2; exit 2 ;;
    esac
    shift
done
if ((SMOKE)); then
    : "${OUT:=$HERE/out/smoke}" "${TASKS:=reach-v3,drawer-close-v3}" "${EPISODES:=3}" "${STEPS:=20}"
    : "${EVAL_EPISODES:=2}" "${THREADS:=1}"
fi
: "${OUT:=$HERE/out/run}" "${TASKS:=mt10}" "${EPISODES:=50}" "${IMAGE_SIZE:=64}" "${STEPS:=}"
: "${CAMERAS:=corner,gripper_pov}"
: "${VARIANTS:=oft full}" "${EVAL_EPISODES:=20}" "${REPLAN:=0}" "${MAX_STEPS:=500}" "${PORT:=8000}"
: "${FORCE:=0}"
if [[ -z "${AVAVLA:-}" ]]; then
    AVAVLA="$(command -v avavla || echo "$REPO/target/release/avavla")"
fi
[[ -x "$AVAVLA" ]] || { echo "no avavla binary at $AVAVLA (cargo build --release -p avavla, or AVAVLA=...)" >&2; exit 1; }
[[ -n "${THREADS:-}" ]] && export RAYON_NUM_THREADS="$THREADS"
PY="$HERE/.venv/bin/python"
[[ -x "$PY" ]] || { echo "no venv: run $HERE/setup.sh first" >&2; exit 1; }
mkdir -p "$OUT/configs" "$OUT/logs"
OUT="$(cd "$OUT" && pwd)"
TIMINGS="$OUT/timings.tsv"
printf 'stage\tseconds\n' > "$TIMINGS"

stage() {  # stage NAME COMMAND...: runs it, logs it to $OUT/logs/NAME.log, times it
    local name="$1"; shift
    echo "== $name: $*"
    local t0=$SECONDS
    if ! "$@" 2>&1 | tee "$OUT/logs/$name.log"; then
        echo "== $name FAILED (log: $OUT/logs/$name.log)" >&2
        exit 1
    fi
    local dt=$((SECONDS - t0))
    printf '%s\t%d\n' "$name" "$dt" >> "$TIMINGS"
    echo "== $name: ${dt} s"
}

SERVER_PID=""
stop_server() {
    if [[ -n "$SERVER_PID" ]] && kill -0 "$SERVER_PID" 2>/dev/null; then
        kill "$SERVER_PID"; wait "$SERVER_PID" 2>/dev/null || true
    fi
    SERVER_PID=""
}
trap stop_server EXIT
wait_for_server() {  # until /healthz answers; fails if the server exits first
    local t0=$SECONDS
    until "$PY" -c "import urllib.request as u; u.urlopen('http://127.0.0.1:$PORT/healthz', timeout=1)" 2>/dev/null; do
        kill -0 "$SERVER_PID" 2>/dev/null || { echo "avavla serve exited:" >&2; cat "$1" >&2; exit 1; }
        ((SECONDS - t0 < 120)) || { echo "avavla serve not up after 120 s" >&2; exit 1; }
        sleep 0.5
    done
}

echo "avavla: $AVAVLA ($("$AVAVLA" --version)); out: $OUT; RAYON_NUM_THREADS=${RAYON_NUM_THREADS:-all}"

# The dataset features and serve request keys of $CAMERAS, and the serve map that reads them.
CAMERA_KEYS="$(echo "$CAMERAS" | sed -e 's/[^,][^,]*/observation.images.&/g')"
SERVE_MAP="$OUT/configs/serve_observation_map.json"
"$PY" - "$CAMERAS" "$HERE/serve_observation_map.json" > "$SERVE_MAP" <<'PY'
import json, sys
m = json.load(open(sys.argv[2]))
m["images"] = ["observation/" + c for c in sys.argv[1].split(",")]
print(json.dumps(m, indent=2))
PY

# 1. Record.
DATA="$OUT/data"
if [[ -f "$DATA/meta/info.json" && "$FORCE" != 1 ]]; then
    echo "== record: reusing $DATA (FORCE=1 to redo)"
else
    stage record "$PY" "$HERE/record.py" --out "$DATA" --overwrite --tasks "$TASKS" \
        --episodes-per-task "$EPISODES" --image-size "$IMAGE_SIZE" --cameras "$CAMERAS"
    stage data-check "$AVAVLA" data check "$DATA" --cameras "$CAMERA_KEYS" \
        --state observation.state --action action
fi

# 2. Train each variant (config copies with STEPS / IMAGE_SIZE applied to both alike).
for v in $VARIANTS; do
    cfg="$OUT/configs/train_$v.toml"
    toml_cameras="\"${CAMERA_KEYS//,/\", \"}\""
    sed -e "s/^image_size = .*/image_size = $IMAGE_SIZE/" \
        -e "s/cameras = \[[^]]*\]/cameras = [$toml_cameras]/" "$HERE/train_$v.toml" > "$cfg"
    if [[ -n "$STEPS" ]]; then
        sed -i -e "s/^steps = .*/steps = $STEPS/" "$cfg"
        if ((STEPS < 100)); then sed -i -e "s/^log_every = .*/log_every = 5/" "$cfg"; fi
    fi
    if [[ -f "$OUT/runs/$v/final/config.toml" && "$FORCE" != 1 ]]; then
        echo "== train-$v: reusing $OUT/runs/$v/final (FORCE=1 to redo)"
        continue
    fi
    rm -rf "$OUT/runs/$v"
    stage "train-$v" "$AVAVLA" train --config "$cfg" --data "$DATA" --out "$OUT/runs/$v"
done

# 3. Serve each and evaluate it.
for v in $VARIANTS; do
    "$AVAVLA" serve --checkpoint "$OUT/runs/$v/final" --port "$PORT" \
        --observation-map "$SERVE_MAP" > "$OUT/logs/serve-$v.log" 2>&1 &
    SERVER_PID=$!
    wait_for_server "$OUT/logs/serve-$v.log"
    stage "eval-$v" "$PY" "$HERE/eval.py" --port "$PORT" --tasks "$TASKS" \
        --episodes-per-task "$EVAL_EPISODES" --image-size "$IMAGE_SIZE" --replan "$REPLAN" \
        --max-steps "$MAX_STEPS" --label "$v" --out "$OUT/eval_$v.json"
    stop_server
done

# 4. Summary.
"$PY" - "$OUT" $VARIANTS <<'PY' | tee "$OUT/summary.md"
import json, sys
from pathlib import Path
out, variants = Path(sys.argv[1]), sys.argv[2:]
res = {v: json.loads((out / f"eval_{v}.json").read_text()) for v in variants}
tasks = next(iter(res.values()))["settings"]["tasks"]
print("| task | " + " | ".join(variants) + " |")
print("|---|" + "---|" * len(variants))
for t in tasks + ["mean"]:
    cells = []
    for v in variants:
        if t == "mean":
            cells.append(f"{100 * res[v]['mean_success_rate']:.1f} %")
        else:
            r = res[v]["per_task"][t]
            lo, hi = r["wilson95"]
            cells.append(f"{r['successes']}/{r['episodes']} [{100 * lo:.0f}, {100 * hi:.0f}]")
    print(f"| {t} | " + " | ".join(cells) + " |")
for v in variants:
    l = res[v]["latency_per_chunk_ms"]
    if l:
        print(f"\n{v}: {l['mean']:.1f} ms per chunk (client round trip, median {l['median']:.1f}, p95 {l['p95']:.1f})", end="")
print()
PY
echo
echo "stage timings (s):"
column -t "$TIMINGS"
