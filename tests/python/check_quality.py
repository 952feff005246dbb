#!/usr/bin/env python3
"""CI check of `harl quality` against an independent reading of its definition.

    python3 tests/python/check_quality.py HARL_BINARY

Simulates a few episodes in two settings with `harl simulate`, labels them with `harl
label` (default configuration, and with thresholds that flag every frame or almost none), runs
`harl quality --json`, and recomputes every count from the logs with the public Python
mcap reader and the schemas the logs embed (mcap_protobuf), following the definition in
README "Label quality": a frame needs yielding when a pedestrian stands on the
carriageway or the crossing, ahead of the ego's front by more than 0 and at most
ahead_m (hidden ones count); with horizon_s > 0 also one heading for the carriageway
that reaches the kerb line within horizon_s. Exit 0 printing the figures, or 1.
"""

import json
import os
import subprocess
import sys
import tempfile

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

KERB = 3.25
EGO, PEDESTRIAN = 1, 2


def truth(sim, ahead_m=35.0, horizon_s=0.0, count_hidden=True):
    out = {}
    with open(sim, "rb") as f:
        for _, _, m, actors in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                topics=["/sim/actors"]):
            ego = next(a for a in actors.actors if a.kind == EGO)
            front = ego.position.x + ego.size.x / 2
            needs, visible = False, False
            for a in actors.actors:
                if a.kind != PEDESTRIAN or (not a.visible and not count_hidden):
                    continue
                gap = a.position.x - front
                if not (0 < gap <= ahead_m):
                    continue
                y, vy = a.position.y, a.velocity.y
                soon = horizon_s > 0 and vy * y < 0 and max(abs(y) - KERB, 0) <= abs(vy) * horizon_s
                if a.on_road or a.on_crossing or soon:
                    needs, visible = True, visible or a.visible
            out[m.log_time] = (needs, visible)
    return out


def flags(labelled):
    with open(labelled, "rb") as f:
        return {m.log_time: label.unsafe for _, _, m, label in
                make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                    topics=["/harl/reward"])}


def counts(t, fl):
    c = dict(frames=0, needing_yield=0, flagged=0, tp=0, fp=0, fn=0, needing_yield_visible=0)
    for time, flag in fl.items():
        if time not in t:
            continue
        needs, visible = t[time]
        c["frames"] += 1
        c["needing_yield"] += needs
        c["needing_yield_visible"] += needs and visible
        c["flagged"] += flag
        c["tp"] += needs and flag
        c["fp"] += flag and not needs
        c["fn"] += needs and not flag
    return c


def main():
    harl = os.path.abspath(sys.argv[1])
    problems = []
    with tempfile.TemporaryDirectory() as tmp:
        sims = []
        for traffic, occlusion, seed in [("low", "full", 11), ("high", "partial", 12)]:
            sim = os.path.join(tmp, f"sim-{traffic}.mcap")
            subprocess.run([harl, "simulate", "-o", sim, "--episodes", "3", "--seed", str(seed),
                            "--traffic", traffic, "--occlusion", occlusion, "--policy", "mixed",
                            "--quiet"], check=True)
            sims.append(sim)
        configs = {"default": "", "all": "[risk]\nthreshold = 1e-9\n", "none": "[risk]\nthreshold = 0.999999\n",
                   "horizon": "[quality]\nhorizon_s = 1.5\nahead_m = 25.0\n",
                   "seen": "[quality]\ncount_hidden = false\n"}
        for sim in sims:
            for name, text in configs.items():
                cfg = os.path.join(tmp, f"{name}.toml")
                with open(cfg, "w") as f:
                    f.write(text)
                lab = sim.replace(".mcap", f".{name}.labelled.mcap")
                subprocess.run([harl, "label", sim, "-o", lab, "--quiet", "--config", cfg, "--allow-empty"],
                               check=True)
                js = os.path.join(tmp, "q.json")
                subprocess.run([harl, "quality", sim, lab, "--config", cfg, "--json", js], check=True,
                               capture_output=True)
                got = json.load(open(js))["overall"]
                kw = {}
                if name == "horizon":
                    kw = dict(horizon_s=1.5, ahead_m=25.0)
                if name == "seen":
                    kw = dict(count_hidden=False)
                want = counts(truth(sim, **kw), flags(lab))
                for k, v in want.items():
                    if got[k] != v:
                        problems.append(f"{os.path.basename(sim)} {name}: {k} = {got[k]}, recomputed {v}")
                if name == "all" and (got["flagged"] != got["frames"] or got["recall"] not in (1.0, None)):
                    problems.append(f"{name}: {got['flagged']} of {got['frames']} flagged, recall "
                                    f"{got['recall']}, with a threshold of 1e-9")
                if name == "default":
                    print(f"check_quality: {os.path.basename(sim)}: {want['frames']} frames, "
                          f"{want['needing_yield']} need yielding, recall {got['recall']:.3f}, "
                          f"precision {got['precision']:.3f}")
    for p in problems:
        print(f"check_quality: {p}")
    if not problems:
        print("check_quality: every count equals the independent recount")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
