#!/usr/bin/env python3
"""Does a labelled log's reward rank collisions below getting through?

    python3 tools/episode_returns.py [--gamma 0.99] LABELLED.mcap [LABELLED.mcap ...]
    python3 tools/episode_returns.py --by-driver [--first N] [--json OUT.json] LABELLED.mcap ...

LABELLED.mcap: `harl label SIM.mcap -o LABELLED.mcap [--config ...]` of a log written by
`harl simulate` (its /sim/episode markers name each episode's setting, driver and
outcome). For every setting (traffic, occlusion), driver and outcome it prints the
episodes' mean return of /harl/reward, undiscounted and discounted by --gamma (harl-train
fit's discount, 0.99, by default), and their mean length in frames. A reward that an
offline learner can use to avoid collisions gives collision episodes the lowest
discounted return; the last lines name every setting where some driver's successful
episodes return less than the collision episodes do (a learner reading that reward has
no reason to prefer getting through to colliding).

--by-driver prints instead, for every driver and setting over all its episodes, the
share that succeeded and the mean return, undiscounted and discounted, then the means
over the settings: with logs of `harl-train eval --record` (the test's own episodes,
the policy directory's name as the driver) labelled by `harl label`, what the labels
pay each policy for its drives beside how often it got through. --first N keeps the
episodes of index below N in each setting (the same episodes for runs of different
lengths on one seed); --json writes {driver: {"success", "return", "discounted",
"settings": {"TRAFFIC OCCLUSION": {"episodes", "success", "return", "discounted"}}}}
(means over the settings; `tools/ope_rank.py --returns` reads it).

Rewards are assigned to episodes by time: a label belongs to the episode whose START and
END markers enclose its log time, both ends included (the collision frame carries the
same time as its END marker).
"""

import argparse
import bisect
import collections
import json
import sys

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

OUTCOMES = {1: "success", 2: "collision", 3: "timeout"}


def episodes(path):
    """(setting, driver, outcome, rewards) for each whole episode of one log."""
    marks, rewards = [], []
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, message, decoded in reader.iter_decoded_messages(
            topics=["/sim/episode", "/harl/reward"]
        ):
            if channel.topic == "/harl/reward":
                rewards.append((message.log_time, decoded.reward))
            elif decoded.event == 1:
                marks.append([message.log_time, None, decoded])
            elif marks and marks[-1][1] is None:
                marks[-1][1] = message.log_time
                marks[-1][2] = decoded
    if not rewards:
        sys.exit(f"{path}: no /harl/reward messages (expected a log written by harl label)")
    rewards.sort(key=lambda r: r[0])
    times = [t for t, _ in rewards]
    for start, end, end_mark in marks:
        if end is None:
            continue
        lo, hi = bisect.bisect_left(times, start), bisect.bisect_right(times, end)
        setting = (end_mark.traffic, end_mark.occlusion)
        outcome = OUTCOMES.get(end_mark.outcome, "unknown")
        yield setting, end_mark.policy, outcome, end_mark.index, [r for _, r in rewards[lo:hi]]


def discounted(rewards, gamma):
    total = 0.0
    for r in reversed(rewards):
        total = r + gamma * total
    return total


SETTINGS = [(t, o) for t in ("low", "medium", "high") for o in ("partial", "full")]


def by_driver(args):
    cells = collections.defaultdict(list)
    for path in args.logs:
        for setting, driver, outcome, index, rewards in episodes(path):
            if args.first is None or index < args.first:
                cells[(driver, setting)].append(
                    (outcome == "success", sum(rewards), discounted(rewards, args.gamma))
                )
    if not cells:
        sys.exit("no whole episodes (expected /sim/episode START and END markers)")
    drivers = sorted({d for d, _ in cells})
    present = [s for s in SETTINGS if any((d, s) in cells for d in drivers)]
    head = "".join(f"{t + ' ' + o:>22s}" for t, o in present)
    print(f"{'driver':16s}{head}{'mean':>22s}")
    print(f"{'':16s}" + f"{'succ % return disc.':>22s}" * (len(present) + 1))
    out = {}
    for d in drivers:
        line, means, settings = f"{d:16s}", [], {}
        for s in present:
            rows = cells.get((d, s))
            if not rows:
                line += f"{'-':>22s}"
                continue
            n = len(rows)
            m = [sum(r[i] for r in rows) / n for i in range(3)]
            means.append(m)
            settings[f"{s[0]} {s[1]}"] = {
                "episodes": n, "success": m[0], "return": m[1], "discounted": m[2]}
            line += f"{100 * m[0]:8.1f}{m[1]:7.1f}{m[2]:7.2f}"
        k = len(means)
        mean = [sum(m[i] for m in means) / k for i in range(3)]
        out[d] = {"success": mean[0], "return": mean[1], "discounted": mean[2],
                  "settings": settings}
        print(line + f"{100 * mean[0]:8.1f}{mean[1]:7.1f}{mean[2]:7.2f}")
    if args.json:
        with open(args.json, "w") as f:
            json.dump(out, f, indent=1)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("logs", nargs="+")
    parser.add_argument("--gamma", type=float, default=0.99)
    parser.add_argument("--by-driver", action="store_true")
    parser.add_argument("--first", type=int)
    parser.add_argument("--json")
    args = parser.parse_args()
    if args.by_driver:
        return by_driver(args)
    if args.first is not None or args.json:
        sys.exit("--first and --json go with --by-driver")
    cells = collections.defaultdict(list)
    for path in args.logs:
        for setting, driver, outcome, _, rewards in episodes(path):
            cells[(setting, driver, outcome)].append(
                (sum(rewards), discounted(rewards, args.gamma), len(rewards))
            )
    if not cells:
        sys.exit("no whole episodes (expected /sim/episode START and END markers)")
    print(f"{'traffic':8s}{'occlusion':10s}{'driver':14s}{'outcome':10s}"
          f"{'episodes':>9s}{'return':>10s}{'discounted':>11s}{'frames':>8s}")
    by_setting = collections.defaultdict(dict)
    for (setting, driver, outcome), rows in sorted(cells.items()):
        n = len(rows)
        mean = [sum(r[i] for r in rows) / n for i in range(3)]
        by_setting[setting][(driver, outcome)] = (n, mean[1])
        print(f"{setting[0]:8s}{setting[1]:10s}{driver:14s}{outcome:10s}"
              f"{n:9d}{mean[0]:10.2f}{mean[1]:11.2f}{mean[2]:8.1f}")
    print()
    for setting, rows in sorted(by_setting.items()):
        crashes = [(n, d) for (_, o), (n, d) in rows.items() if o == "collision"]
        if not crashes:
            continue
        crash = sum(n * d for n, d in crashes) / sum(n for n, _ in crashes)
        worse = sorted(
            f"{driver} {d:.2f}"
            for (driver, o), (_, d) in rows.items()
            if o == "success" and d < crash
        )
        verdict = ("successes below collisions: " + ", ".join(worse)) if worse else "collisions lowest"
        print(f"{setting[0]} {setting[1]}: collision episodes {crash:.2f} discounted; {verdict}")


if __name__ == "__main__":
    main()
