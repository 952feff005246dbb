#!/usr/bin/env python3
"""How well off-policy evaluation ranks policies: Spearman's rank correlation between
`harl-train ope --json` estimates and `harl-train eval --json` mean success rates, and
between the estimates and the mean share of episodes without a collision (the labels'
reward charges for collisions and for speed near hazards but pays nothing for arriving,
so FQE in their units does not count a timeout as a failure).

    python3 tools/ope_rank.py [--returns RETURNS.json] NAME=OPE.json,EVAL.json ...

Prints one line per policy (estimate, its 95 % interval, mean success and collision
rate over the eval's settings) and both correlations over all of them (tied values
share their mean rank). With --returns (`tools/episode_returns.py --by-driver --json`
of the policies' recorded test episodes, `harl-train eval --record`, labelled as the
policies' training logs were; NAME the driver there, the policy directory's name): each
policy's mean discounted return in the test as well, the correlation of FQE's estimate
with it (is FQE right about the return it estimates?) and of that return with success
(do the labels pay for getting through?).
"""

import json
import sys


def ranks(values):
    order = sorted(range(len(values)), key=lambda i: values[i])
    r = [0.0] * len(values)
    i = 0
    while i < len(order):
        j = i
        while j + 1 < len(order) and values[order[j + 1]] == values[order[i]]:
            j += 1
        for k in range(i, j + 1):
            r[order[k]] = (i + j) / 2 + 1
        i = j + 1
    return r


def pearson(a, b):
    n = len(a)
    ma, mb = sum(a) / n, sum(b) / n
    cov = sum((x - ma) * (y - mb) for x, y in zip(a, b))
    va = sum((x - ma) ** 2 for x in a) ** 0.5
    vb = sum((y - mb) ** 2 for y in b) ** 0.5
    return cov / (va * vb) if va and vb else float("nan")


def main():
    rows, args, returns = [], sys.argv[1:], None
    if args[:1] == ["--returns"]:
        if len(args) < 2:
            sys.exit("ope_rank: --returns: expected a file")
        with open(args[1]) as f:
            returns = json.load(f)
        args = args[2:]
    for arg in args:
        name, _, files = arg.partition("=")
        ope_path, _, eval_path = files.partition(",")
        if not eval_path:
            sys.exit(f"ope_rank: {arg}: expected NAME=OPE.json,EVAL.json")
        with open(ope_path) as f:
            ope = json.load(f)
        with open(eval_path) as f:
            cells = json.load(f)["cells"]
        # Rounded so that equal means reached by sums in another order tie.
        success = round(sum(c["success"] for c in cells) / len(cells), 9)
        collision = round(sum(c["collision"] for c in cells) / len(cells), 9)
        rows.append((name, ope["estimate"], ope["low"], ope["high"], success, collision))
    if len(rows) < 3:
        sys.exit("ope_rank: expected at least three policies")
    if returns is not None:
        missing = [r[0] for r in rows if r[0] not in returns]
        if missing:
            sys.exit(f"ope_rank: --returns: no recorded episodes of {', '.join(missing)}")
    for name, est, lo, hi, success, collision in sorted(rows, key=lambda r: r[4]):
        recorded = "" if returns is None else f"  test return {returns[name]['discounted']:8.3f}"
        print(
            f"{name:24s} FQE {est:8.3f} [{lo:8.3f}, {hi:8.3f}]  "
            f"success {100 * success:5.1f} %  collision {100 * collision:5.1f} %{recorded}"
        )
    fqe = ranks([r[1] for r in rows])
    rho = pearson(fqe, ranks([r[4] for r in rows]))
    print(f"Spearman rank correlation over {len(rows)} policies: {rho:.3f}")
    rho = pearson(fqe, ranks([-r[5] for r in rows]))
    print(f"against the share of episodes without a collision: {rho:.3f}")
    if returns is not None:
        test = ranks([returns[r[0]]["discounted"] for r in rows])
        print(f"FQE against the test's discounted return: {pearson(fqe, test):.3f}")
        print(f"the test's return against success: {pearson(test, ranks([r[4] for r in rows])):.3f}")


if __name__ == "__main__":
    main()
