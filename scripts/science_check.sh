#!/usr/bin/env bash
# Science check (not part of CI): the trend of the paper's Fig. 4a at small
# scale. On one task, LAPO's action-probe MSE with distractors should be
# clearly worse than without, and LAPO-Twin (clean next frame as the FDM
# target) should close most of that gap.
#
# Usage: scripts/science_check.sh [BIN_DIR]   (default: target/release)
# Outputs: runs/science/ (datasets, runs), docs/science/ (report + plots).
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
BIN="${1:-$ROOT/target/release}"
OUT="$ROOT/runs/science"
DOCS="$ROOT/docs/science"
TASK="${TASK:-reach}"
EPISODES="${EPISODES:-64}"
STEPS="${STEPS:-150}"
mkdir -p "$OUT" "$DOCS"
log() { printf '[science] %s\n' "$*"; }

# The same seed gives the same trajectories with and without distractors:
# the env and the background video have separate random streams.
for d in procedural none; do
  data="$OUT/$TASK-$d.h5"
  [[ -f "$data" ]] || "$BIN/promptlam-env" collect --task "$TASK" --episodes "$EPISODES" --labeled 0 \
    --img-size 64 --episode-steps "$STEPS" --distractors "$d" --seed 0 --out "$data"
done

# Reduced widths so the three runs fit in well under an hour on 2 cores.
EPOCHS="${EPOCHS:-6}"
IDM_SCALE="${IDM_SCALE:-1}"
RUNS="$OUT/epochs-$EPOCHS-scale-$IDM_SCALE"
common=(--device auto --set "lam.idm_encoder_scale=$IDM_SCALE" --set "lam.num_epochs=$EPOCHS" --checkpoint-every 100)
train() { # NAME DATASET TARGET
  local run="$RUNS/$1"
  if [[ -f "$run/lam_summary.json" ]]; then log "$1 done"; return; fi
  local resume=()
  [[ -d "$run/checkpoints" ]] && resume=(--resume)
  log "training $1"
  "$BIN/trainer" train-lam --dataset "$2" --run-dir "$run" "${common[@]}" --set "lam.target=$3" "${resume[@]}"
}
train lapo-distracted "$OUT/$TASK-procedural.h5" next
train lapo-clean "$OUT/$TASK-none.h5" next
train lapo-twin-distracted "$OUT/$TASK-procedural.h5" twin

"$BIN/trainer" report --runs "$RUNS/lapo-distracted" "$RUNS/lapo-clean" "$RUNS/lapo-twin-distracted" --out "$DOCS" >/dev/null
probe() { sed -n 's/.*"final_probe_mse": \([0-9.e+-]*\).*/\1/p' "$RUNS/$1/lam_summary.json"; }
d=$(probe lapo-distracted); c=$(probe lapo-clean); t=$(probe lapo-twin-distracted)
{
  echo "# Science check: $TASK, $EPISODES episodes x $STEPS steps, 64 px, $EPOCHS epochs, IDM scale $IDM_SCALE"
  echo
  echo "| run | final probe MSE | ratio to LAPO without distractors |"
  echo "|---|---|---|"
  echo "| LAPO, with distractors | $d | $(awk "BEGIN{printf \"%.2f\", $d/$c}") |"
  echo "| LAPO, without distractors | $c | 1.00 |"
  echo "| LAPO-Twin, with distractors | $t | $(awk "BEGIN{printf \"%.2f\", $t/$c}") |"
  echo
  echo "Plots: probe_mse_curve.png, final_probe_mse.png; tables: report.md."
} > "$DOCS/README.md"
cat "$DOCS/README.md"
