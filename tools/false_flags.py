#!/usr/bin/env python3
"""Why c_t flags frames that need no yielding, on a log of harl's simulator.

    python3 tools/false_flags.py [--min-pixels N] LABELLED.mcap [LABELLED.mcap ...]

LABELLED.mcap: `harl label SIM.mcap -o LABELLED.mcap [--config ...]` of a log written by
`harl simulate` (the labelled log keeps /sim/actors). A frame needs yielding as `harl
quality`'s default definition says: a pedestrian on the carriageway or the crossing,
ahead of the ego's front, within 35 m, seen or hidden. Each false flag is put under the
first cause that fits:
- the scripted pedestrian of a "visible then hidden" episode (it starts on the sidewalk
  beside the occluder) waits there, within 35 m, in view or hidden;
- a pedestrian stands within 0.5 m of the kerb, off the road;
- other.
It also prints two bounds set by what the camera shows, not by harl's rules, for a
labeller that is right on every other frame: the precision it reaches when it flags
every frame in which the waiting pedestrian is hidden, and the recall it keeps when it
flags none (it then misses that pedestrian once it walks out onto the road unseen).
With --min-pixels N a pedestrian showing fewer than N pixels of the semantic map counts
as hidden (a labeller that finds pedestrians as blobs of at least N pixels cannot see
it; 1, the default: any pixel in view).
"""

import argparse
import collections

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

KERB_M = 3.25  # harl's simulator: lane width, the kerbs at y = +-3.25 m
AHEAD_M = 35.0
PEDESTRIAN, EGO = 2, 1  # harl.v1.Actor.Kind
WAITING, WALKING = 1, 2  # harl.v1.Actor.Activity


def read(path):
    truths, labels = {}, {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, channel, message, decoded in reader.iter_decoded_messages(
            topics=["/sim/actors", "/harl/reward"]
        ):
            target = truths if channel.topic == "/sim/actors" else labels
            target[message.log_time] = decoded
    return truths, labels


def count(path, min_pixels=1):
    truths, labels = read(path)
    script = {}
    c = collections.Counter()
    for t in sorted(labels):
        actors, label = truths.get(t), labels[t]
        if actors is None:
            continue
        ego = next(a for a in actors.actors if a.kind == EGO)
        front = ego.position.x + ego.size.x / 2
        scripted = next(a for a in actors.actors if a.kind == PEDESTRIAN and a.scripted)
        # The script is known from where its pedestrian stands at the episode's start.
        script.setdefault(actors.episode, abs(scripted.position.y) > KERB_M)
        ahead = [
            a
            for a in actors.actors
            if a.kind == PEDESTRIAN and 0 < a.position.x - front <= AHEAD_M
        ]
        need = any(a.on_road or a.on_crossing for a in ahead)
        gap = scripted.position.x - front
        waiting = (
            script[actors.episode]
            and 0 < gap <= AHEAD_M
            and not (scripted.on_road or scripted.on_crossing)
            and scripted.activity in (WAITING, WALKING)
        )
        seen = scripted.visible_pixels >= min_pixels
        c["needing yield"] += need
        # Needing yield only because that script's pedestrian walked out unseen.
        others = any(
            (a.on_road or a.on_crossing) and not a.scripted for a in ahead
        )
        if need and script[actors.episode] and not seen and not others:
            c["needing yield, its pedestrian on the road hidden"] += 1
        c["flagged, needing yield"] += label.unsafe and need
        if not need and waiting and not seen:
            c["no yield needed, waiting pedestrian hidden"] += 1
        if label.unsafe and not need:
            c["false flags"] += 1
            if waiting:
                where = "in view" if seen else "hidden"
                c[f"  waiting pedestrian beside the occluder, {where}"] += 1
            elif any(0 < abs(a.position.y) - KERB_M <= 0.5 for a in ahead):
                c["  a pedestrian within 0.5 m of the kerb"] += 1
            else:
                c["  other"] += 1
    return c


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--min-pixels", type=int, default=1)
    parser.add_argument("logs", nargs="+")
    args = parser.parse_args()
    for path in args.logs:
        c = count(path, args.min_pixels)
        tp, fp = c["flagged, needing yield"], c["false flags"]
        print(f"{path}: precision {tp / max(1, tp + fp):.3f}")
        for key in sorted(c):
            print(f"  {key:55s} {c[key]}")
        need, hidden = c["needing yield"], c["no yield needed, waiting pedestrian hidden"]
        print(f"  precision bound, every hidden waiting frame flagged: {need / max(1, need + hidden):.3f}")
        out = c["needing yield, its pedestrian on the road hidden"]
        print(f"  recall bound, none of them flagged: {(need - out) / max(1, need):.3f}")


if __name__ == "__main__":
    main()
