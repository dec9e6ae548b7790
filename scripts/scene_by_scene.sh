#!/usr/bin/env bash
# One rgm-benchmark run per scene of a split, smallest scene first, each scene's results kept in
# RECORDS/<scene>/ (results.json, pairs.jsonl, est_traj/: ~1 kB a pair, small enough to commit), so a
# run longer than a working session goes on in the next one; a scene with a record is skipped, an
# interrupted scene resumes from its cache under WORK/<scene>. benchmarks.merge_scene_runs then
# prints the split's table from the records.
#
#   scripts/scene_by_scene.sh SPLIT BENCHMARK_ROOT RECORDS WORK [rgm-benchmark arguments...]
#
# e.g. the held-out folds, turned, with the Manhattan search (docs/real_training.md):
#   scripts/scene_by_scene.sh 3DLoMatch <configs/benchmarks> benchmarks/records/held_out_search_turned/3DLoMatch \
#       data/runs/scenes_lo --fragments-root <test> --checkpoint-per-scene rgm_scene/checkpoints/real_fold_A.pt \
#       rgm_scene/checkpoints/real_fold_B.pt --num-corr 5000 --num-workers 0 --no-progress --rotate 0 \
#       --rotation-hypotheses 24 --rotation-frame manhattan --moved-cloud tgt
# or the FPFH baseline at the literature's 0.025 m (the default config's voxel):
#   scripts/scene_by_scene.sh 3DMatch <configs/benchmarks> benchmarks/records/fpfh_voxel0.025/3DMatch \
#       data/runs/fpfh_3dm --fragments-root <test> --method fpfh --no-progress
set -euo pipefail
if [ $# -lt 4 ]; then
  echo "usage: $0 SPLIT BENCHMARK_ROOT RECORDS WORK [rgm-benchmark arguments...]" >&2
  exit 2
fi
SPLIT=$1; BENCH=$(cd "$2" && pwd); RECORDS=$3; WORK=$4; shift 4
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
RGM_BENCHMARK="${RGM_BENCHMARK:-$ROOT/.venv/bin/rgm-benchmark}"
[ -d "$BENCH/$SPLIT" ] || { echo "$0: error: split folder not found: $BENCH/$SPLIT" >&2; exit 2; }
[ -x "$RGM_BENCHMARK" ] || { echo "$0: error: rgm-benchmark not found at $RGM_BENCHMARK (set RGM_BENCHMARK)" >&2; exit 2; }

# scenes by pair count (gt.log: 5 lines a pair), fewest first, so short scenes are kept early
scenes=$(for d in "$BENCH/$SPLIT"/*/; do
  s=$(basename "$d"); [ -f "$d/gt.log" ] && echo "$(( $(wc -l < "$d/gt.log") / 5 )) $s"; done | sort -n | cut -d' ' -f2)
for scene in $scenes; do
  if [ -f "$RECORDS/$scene/results.json" ]; then
    echo "[scene_by_scene] $scene: kept in $RECORDS/$scene, skipped"; continue
  fi
  lists="$WORK/lists/$scene"
  mkdir -p "$lists/$SPLIT"
  ln -sfn "$BENCH/$SPLIT/$scene" "$lists/$SPLIT/$scene"
  out="$WORK/$scene"
  echo "[scene_by_scene] $scene: $(date -u +%H:%M:%S) -> $out"
  "$RGM_BENCHMARK" --split "$SPLIT" --benchmark-root "$lists" --out "$out" "$@"
  mkdir -p "$RECORDS/$scene.part"
  cp "$out/results.json" "$RECORDS/$scene.part/"
  if [ -f "$out/pairs.jsonl" ]; then cp "$out/pairs.jsonl" "$RECORDS/$scene.part/"
  else cat "$out"/per_checkpoint/*/pairs.jsonl > "$RECORDS/$scene.part/pairs.jsonl"; fi
  [ ! -d "$out/est_traj" ] || cp -r "$out/est_traj" "$RECORDS/$scene.part/"
  mv "$RECORDS/$scene.part" "$RECORDS/$scene"   # a record appears whole or not at all
  echo "[scene_by_scene] $scene: $(date -u +%H:%M:%S) kept in $RECORDS/$scene"
done
