#!/usr/bin/env bash
# Resume the cost study ("Is closed-loop training worth its cost?") on any machine, from the
# trainings committed in docs/results/cost/runs: copies each finished training's last.pt (and its
# metrics.csv, config.json) into results/cost/runs where that folder has none, and the run's
# fingerprint (run.json) where results/cost has none, then runs `rectify reproduce --preset cost`,
# which regenerates the data (seeded, about 10 min), skips every training whose last.pt has reached
# its steps and trains the rest. Never overwrites anything already in results/cost.
#   scripts/resume_cost_study.sh            # JOBS=2 to train two stages at a time
set -euo pipefail
cd "$(dirname "$0")/.."
OUT=results/cost  # the stages' configs name this folder: it cannot move
SAVED=docs/results/cost
RECTIFY="${RECTIFY:-rectify}"
mkdir -p "$OUT/runs"
[ -e "$OUT/run.json" ] || cp "$SAVED/run.json" "$OUT/run.json"
for stage in "$SAVED"/runs/*/; do
    name=$(basename "$stage")
    if [ ! -e "$OUT/runs/$name/last.pt" ]; then
        mkdir -p "$OUT/runs/$name"
        cp "$stage"/* "$OUT/runs/$name/"
        echo "resume_cost_study: restored $name" >&2
    fi
done
exec "$RECTIFY" reproduce --preset cost --out "$OUT" --jobs "${JOBS:-1}" --threads 1
