# Shared by tools/paper_experiment.sh and tools/table_experiment.sh (sourced once $out
# is set): the binaries ($HARL and $HARL_TRAIN, else target/release/{harl,harl-train}),
# OUT itself and the feature cache under it ($HARL_CACHE_DIR, else OUT/cache).
harl=${HARL:-target/release/harl}
train=${HARL_TRAIN:-target/release/harl-train}
mkdir -p "$out"
export HARL_CACHE_DIR=${HARL_CACHE_DIR:-$out/cache}

timed() { # NAME CMD...: runs CMD, appends NAME and its wall seconds to $out/times.tsv
  local name=$1 t0 t1
  shift
  t0=$(date +%s.%N)
  "$@"
  t1=$(date +%s.%N)
  awk -v n="$name" -v a="$t0" -v b="$t1" 'BEGIN { printf "%s\t%.1f\n", n, b - a }' >> "$out/times.tsv"
}

# DIR PREFIX EPISODES FIRST_SEED [LABEL FLAGS...]: mixed-policy episodes in the six
# settings (seeds FIRST_SEED onwards, one a setting) as DIR/sim-TRAFFIC-OCCLUSION.mcap,
# labelled into DIR/PREFIX-TRAFFIC-OCCLUSION.mcap; a log already there is kept.
simulate_and_label() {
  local dir=$1 prefix=$2 per=$3 seed=$4 traffic occlusion sim lab
  shift 4
  mkdir -p "$dir"
  for traffic in low medium high; do
    for occlusion in partial full; do
      sim="$dir/sim-$traffic-$occlusion.mcap"
      lab="$dir/$prefix-$traffic-$occlusion.mcap"
      [ -e "$sim" ] || timed "simulate $traffic $occlusion" "$harl" simulate -o "$sim" \
        --episodes "$per" --seed "$seed" --traffic "$traffic" --occlusion "$occlusion" --policy mixed
      [ -e "$lab" ] || timed "label $traffic $occlusion" "$harl" label "$sim" -o "$lab" --quiet "$@"
      seed=$((seed + 1))
    done
  done
}
