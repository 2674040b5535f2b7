#!/usr/bin/env bash
# The main job on an embedded default: simulate a small PV survey (3 strips), match and
# triangulate it offline with process_bag, score it against the ground truth with evaluate, and
# print where everything is. Usage: tools/demo.sh [OUT_DIR]   (default out/demo)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
BIN="$ROOT/.venv/bin"
OUT="${1:-$ROOT/out/demo}"
SURVEY="$OUT/survey"
RUN="$OUT/run-$(date +%Y%m%d-%H%M%S)"

if [ ! -f "$SURVEY/survey.mcap" ]; then
  echo "== simulating a 3-strip survey of the default dense PV station into $SURVEY"
  "$BIN/simulate_flight" --output "$SURVEY" --strips 3 --images-per-strip 12 --seed 7 --mcap
else
  echo "== reusing the survey in $SURVEY"
fi
echo "== matching and triangulating (process_bag) into $RUN"
"$BIN/process_bag" "$SURVEY/survey.mcap" -o "$RUN"
echo "== scoring against the ground truth (evaluate)"
"$BIN/evaluate" "$RUN" --truth "$SURVEY/truth" --json "$RUN/evaluation.json"
echo
echo "outputs in $RUN:"
ls -1 "$RUN" | sed 's/^/  /'
