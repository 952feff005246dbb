"""tools/flag_sensitivity.py: its perturbations on small maps, and on a simulator fixture
a copy left as it is labels as the log does while a grown copy does not.

    python3 tests/python/check_flag_sensitivity.py HARL
"""

import json
import os
import subprocess
import sys
import tempfile

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
sys.path.insert(0, os.path.join(REPO, "tools"))
import flag_sensitivity as fs  # noqa: E402


def maps():
    road, side, ped = 1, 2, fs.PEDESTRIAN
    m = np.full((8, 8), road, dtype=np.uint8)
    m[:, :3] = side
    m[2:5, 3:6] = ped  # a 3x3 pedestrian at the kerb
    grown = fs.perturb(m, "dilate")
    assert (grown == ped).sum() == 25, grown
    shrunk = fs.perturb(m, "erode")
    assert (shrunk == ped).sum() == 1 and shrunk[3, 4] == ped, shrunk
    # The pixels a pedestrian leaves take the nearest class that was no pedestrian.
    assert shrunk[2, 3] in (road, side) and shrunk[2, 5] == road, shrunk
    down = fs.perturb(m, "down")
    assert (down == ped).sum() == 9 and (down[3:6, 3:6] == ped).all() and down[2, 4] == road, down
    up = fs.perturb(m, "up")
    assert (up[1:4, 3:6] == ped).all() and up[4, 4] == road, up
    assert (fs.perturb(m, "none") == m).all()


def fixture(harl):
    log = os.path.join(REPO, "fixtures", "sim_low_full.mcap")
    with tempfile.TemporaryDirectory() as tmp:
        truth = fs.flags(harl, log, os.path.join(tmp, "truth.mcap"))
        same = os.path.join(tmp, "same.mcap")
        fs.rewrite(log, same, "none")
        assert fs.flags(harl, same, os.path.join(tmp, "same-labelled.mcap")) == truth
        out = os.path.join(tmp, "s.json")
        subprocess.run([sys.executable, os.path.join(REPO, "tools", "flag_sensitivity.py"), "--harl", harl,
                        log, "--json", out], check=True, stdout=subprocess.DEVNULL)
        with open(out) as f:
            result = json.load(f)
    row = result["logs"]["sim_low_full.mcap"]
    assert row["frames"] == len(truth) and row["unsafe"] == sum(truth), row
    assert sum(truth) > 10, row
    # Grown far pedestrians reach the 12 pixels of a blob: more frames unsafe.
    assert row["dilate"]["unsafe"] > row["unsafe"] and row["dilate"]["agreement"] < 1.0, row
    assert set(result["pooled"]) == set(fs.WAYS), result["pooled"]


if __name__ == "__main__":
    maps()
    fixture(sys.argv[1])
    print("check_flag_sensitivity: ok")
