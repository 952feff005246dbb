#!/usr/bin/env bash
# The paper's main experiment end to end, on this machine:
#   tools/paper_experiment.sh OUT [EPISODES_PER_SETTING] [STEPS] [EVAL_EPISODES]
# (defaults 17, 100000, 100). Simulates mixed-policy episodes in the six settings
# (seeds 1..6, disjoint from the collision test's), labels them with their ground-truth
# maps, trains the encoder, then IQL and BC on Gen labels, IQL on UDS labels and IQL
# without attention, evaluates each in all six settings and writes OUT/table.md.
# Each stage is skipped when its output exists, so a cut-off run goes on where it
# stopped (a policy whose eval is missing is re-evaluated; a fit resumes from its
# checkpoint). Wall times go to OUT/times.tsv. Binaries: $HARL and $HARL_TRAIN, else
# target/release/{harl,harl-train}.
set -euo pipefail
cd "$(dirname "$0")/.."
out=${1:?usage: tools/paper_experiment.sh OUT [EPISODES_PER_SETTING] [STEPS] [EVAL_EPISODES]}
per=${2:-17}
steps=${3:-100000}
eval_n=${4:-100}
# shellcheck source=tools/experiment_lib.sh
. tools/experiment_lib.sh

simulate_and_label "$out/logs" lab "$per" 1
logs=("$out"/logs/lab-*.mcap)
"$train" dataset --data "${logs[@]}"

[ -e "$out/enc/config.toml" ] || timed encoder "$train" encoder --data "${logs[@]}" --out "$out/enc"

run() { # NAME FIT-FLAGS...
  local name=$1
  shift
  if [ ! -e "$out/$name/summary.json" ]; then
    local resume=()
    [ -d "$out/$name/checkpoint" ] && resume=(--resume)
    timed "fit $name" "$train" fit --data "${logs[@]}" --encoder "$out/enc" --out "$out/$name" \
      --steps "$steps" "$@" "${resume[@]}"
  fi
  [ -e "$out/$name.eval.json" ] || timed "eval $name" "$train" eval --policy "$out/$name" \
    --episodes "$eval_n" --json "$out/$name.eval.json"
}
run iql-gen --algo iql
run bc-gen --algo bc
run iql-uds --algo iql --uds 0.5
run iql-noatt --algo iql --no-attention

python3 - "$out" <<'EOF'
import json, sys, pathlib
out = pathlib.Path(sys.argv[1])
paper = {("low", "partial"): 100, ("low", "full"): 96, ("medium", "partial"): 98,
         ("medium", "full"): 93, ("high", "partial"): 98, ("high", "full"): 91}
runs = ["iql-gen", "bc-gen", "iql-uds", "iql-noatt"]
cells = {r: {(c["traffic"], c["occlusion"]): c for c in json.loads((out / f"{r}.eval.json").read_text())["cells"]} for r in runs}
lines = ["| traffic | occlusion | paper IQL (Gen) | " + " | ".join(runs) + " |",
         "| --- | --- | --- | " + " | ".join("---" for _ in runs) + " |"]
for key, ref in paper.items():
    row = []
    for r in runs:
        c = cells[r][key]
        row.append(f"{100 * c['success']:.0f} / {100 * c['collision']:.0f} / {100 * c['timeout']:.0f}")
    lines.append(f"| {key[0]} | {key[1]} | {ref} | " + " | ".join(row) + " |")
text = "success / collision / timeout, % of episodes\n\n" + "\n".join(lines) + "\n"
(out / "table.md").write_text(text)
print(text)
EOF
