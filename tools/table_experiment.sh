#!/usr/bin/env bash
# The paper's whole comparison table (issue 12) from nothing, on this machine:
#   tools/table_experiment.sh OUT [EPISODES_PER_SETTING] [STEPS] [EVAL_EPISODES]
# (defaults 67, 30000, 100). Simulates mixed-policy episodes in the six settings
# (seeds 1..6, disjoint from the collision test's), labels them with the motion preset
# counting pedestrians who reach the road within 2 s (OUT/h2.toml), trains the encoder
# (1,000 steps), then runs `harl-train table` with the labels' own tracker as the
# policy's risk rows. Every stage is skipped when its output exists and the table
# resumes its cells, so a cut-off run goes on where it stopped. Wall times go to
# OUT/times.tsv. Binaries: $HARL and $HARL_TRAIN, else target/release/{harl,harl-train};
# $TABLE_ARGS adds flags to `harl-train table` (e.g. "--accept-by-sim 3"). Last, FQE
# judges every finished cell on held-out episodes and tools/ope_rank.py ranks them
# against their success (OUT/ope_rank.txt).
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:?usage: tools/table_experiment.sh OUT [EPISODES_PER_SETTING] [STEPS] [EVAL_EPISODES]}
per=${2:-67}
steps=${3:-30000}
eval_n=${4:-100}
# shellcheck source=tools/experiment_lib.sh
. tools/experiment_lib.sh

if [ ! -e "$out/h2.toml" ]; then
  "$harl" config --preset motion | awk '
    /^\[/ { table = $0 }
    table == "[risk.motion]" && $1 == "horizon_s" { print "horizon_s = 2.0"; next }
    { print }' > "$out/h2.toml.part"
  grep -q '^horizon_s = 2.0$' "$out/h2.toml.part" || { echo "no [risk.motion] horizon_s in the motion preset" >&2; exit 1; }
  mv "$out/h2.toml.part" "$out/h2.toml"
fi

simulate_and_label "$out/logs" h2 "$per" 1 --config "$out/h2.toml"
logs=("$out"/logs/h2-*.mcap)

[ -e "$out/enc/config.toml" ] || timed encoder "$train" encoder --data "${logs[@]}" --out "$out/enc"
timed table "$train" table --data "${logs[@]}" --encoder "$out/enc" --out "$out/table" \
  --steps "$steps" --episodes "$eval_n" --seed 1 --risk-features "$out/h2.toml" ${TABLE_ARGS:-}

# FQE against the collision test: every finished cell judged on held-out episodes
# (seeds 701..706, 5 a setting, labelled the same way), ranked against its success.
simulate_and_label "$out/heldout" h2 5 701 --config "$out/h2.toml"
pairs=()
for run in "$out"/table/runs/*/; do
  run=${run%/}
  [ -e "$run/eval.json" ] || continue
  [ -e "$run/ope.json" ] || timed "ope $(basename "$run")" "$train" ope --policy "$run" \
    --data "$out"/heldout/h2-*.mcap --json "$run/ope.json"
  pairs+=("$(basename "$run")=$run/ope.json,$run/eval.json")
done
python3 tools/ope_rank.py "${pairs[@]}" | tee "$out/ope_rank.txt"
