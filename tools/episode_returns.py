#!/usr/bin/env python3
"""Does a labelled log's reward rank collisions below getting through?

    python3 tools/episode_returns.py [--gamma 0.99] LABELLED.mcap [LABELLED.mcap ...]

LABELLED.mcap: `harl label SIM.mcap -o LABELLED.mcap [--config ...]` of a log written by
`harl simulate` (its /sim/episode markers name each episode's setting, driver and
outcome). For every setting (traffic, occlusion), driver and outcome it prints the
episodes' mean return of /harl/reward, undiscounted and discounted by --gamma (harl-train
fit's discount, 0.99, by default), and their mean length in frames. A reward that an
offline learner can use to avoid collisions gives collision episodes the lowest
discounted return; the last lines name every setting where some driver's successful
episodes return less than the collision episodes do (a learner reading that reward has
no reason to prefer getting through to colliding).

Rewards are assigned to episodes by time: a label belongs to the episode whose START and
END markers enclose its log time, both ends included (the collision frame carries the
same time as its END marker).
"""

import argparse
import bisect
import collections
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
        yield setting, end_mark.policy, outcome, [r for _, r in rewards[lo:hi]]


def discounted(rewards, gamma):
    total = 0.0
    for r in reversed(rewards):
        total = r + gamma * total
    return total


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("logs", nargs="+")
    parser.add_argument("--gamma", type=float, default=0.99)
    args = parser.parse_args()
    cells = collections.defaultdict(list)
    for path in args.logs:
        for setting, driver, outcome, rewards in episodes(path):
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
