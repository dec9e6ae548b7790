#!/usr/bin/env bash
# Quick start, command 1: the main job on the embedded default. Generates the SynthMatch test
# splits if absent, then benchmarks the shipped checkpoint on Synth3DMatch and Synth3DLoMatch.
set -euo pipefail
cd "$(dirname "$0")"
source scripts/bootstrap.sh
ROOT="${RGM_SYNTH_ROOT:-data/synthmatch}"
if [ ! -d "$ROOT/Synth3DLoMatch" ]; then
  echo "[run_default] generating the SynthMatch test split into $ROOT"
  python -m rgm_scene.data.synthmatch --root "$ROOT" --split test --seed 0
fi
CKPT=checkpoints/synthmatch.pt
for split in Synth3DMatch Synth3DLoMatch; do
  OUT="out/default/$split"
  # Results of an earlier checkpoint (e.g. before a pull) are stale here: start that folder afresh.
  python - "$OUT" "$CKPT" <<'PY'
import hashlib, json, shutil, sys
from pathlib import Path
out, ckpt = Path(sys.argv[1]), Path(sys.argv[2])
ident = out / "cache" / "identity.json"
if ident.is_file() and json.loads(ident.read_text()).get("checkpoint_sha256") != hashlib.sha256(ckpt.read_bytes()).hexdigest():
    print(f"[run_default] {out} holds results of another checkpoint; removing it")
    shutil.rmtree(out)
PY
  python -m rgm_scene.cli benchmark --split "$split" --data-root "$ROOT" \
    --checkpoint "$CKPT" --out "$OUT" "$@"
done
echo "[run_default] tables: out/default/*/results.md"
