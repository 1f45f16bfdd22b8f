#!/usr/bin/env bash
# Streaming benchmark (docs/performance.md, "Streaming outpaces training"): trains
# benches/streaming.toml on a LeRobot video dataset twice with the same binary, once with
# every frame decoded up front (the default 4 GB cache holds them) and once streamed
# through a small cache, and prints each run's wall time, peak RSS, and the frame store's
# decode rate against the rate the steps consumed frames; then the decode rate of the
# dataset's first video files on one thread with each decoder the binary has (`avavla data
# decode-bench`; a binary built with `--features ffmpeg` adds FFmpeg's row beside rav1d's).
#   benches/streaming.sh DATASET [CACHE_MB (default 16)] [AVAVLA (default target/release/avavla)]
# A 1,000-episode video dataset: `avavla sim demos --episodes 1000 --out png` then
# `python benches/video_dataset.py png av1` (the real lerobot re-encodes it as AV1).
set -euo pipefail
data=$1
cache=${2:-16}
bin=${3:-target/release/avavla}
here=$(cd "$(dirname "$0")" && pwd)
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
sed "s/^allow_partial = true$/allow_partial = true\nframe_cache_mb = $cache/" \
  "$here/streaming.toml" > "$work/streamed.toml"
printf '| run | wall s | peak RSS MB | summary |\n|---|---|---|---|\n'
for run in resident streamed; do
  config="$here/streaming.toml"
  [ "$run" = streamed ] && config="$work/streamed.toml"
  RAYON_NUM_THREADS=1 /usr/bin/time -v "$bin" train --config "$config" --data "$data" \
    --out "$work/$run" > "$work/$run.out" 2> "$work/$run.time"
  rss=$(awk '/Maximum resident set size/ {printf "%.0f", $6 / 1024}' "$work/$run.time")
  wall=$(awk '/Elapsed \(wall clock\)/ {print $8}' "$work/$run.time")
  frames=$(grep -h "frames streamed" "$work/$run.out" || echo "all frames decoded up front")
  printf '| %s | %s | %s | %s |\n' "$run" "$wall" "$rss" "$frames"
done
echo
mapfile -t videos < <(find "$data/videos" -name '*.mp4' | sort | head -n 2)
if [ "${#videos[@]}" -gt 0 ]; then
  "$bin" data decode-bench "${videos[@]}"
fi
