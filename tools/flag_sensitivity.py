#!/usr/bin/env python3
"""How far the unsafe flag moves when the pedestrians of a ground-truth map are one
pixel off: what `harl label --model` agreement with the ground truth asks of a UNet.

    python3 tools/flag_sensitivity.py --harl target/release/harl LOG... [--json FILE]

LOG: a log with ground-truth maps (`harl simulate`; /camera/semantic as
foxglove.RawImage, one byte a pixel). For each log, `harl label` runs on the log as it
is and on copies whose /camera/semantic has every pedestrian pixel (class 12) changed
one way:
- dilate: the pedestrians grown by one pixel all round (8-neighbourhood);
- erode: shrunk by one pixel all round;
- down / up: moved one row down / up.
A pixel a pedestrian leaves takes the class of the nearest pixel that was no
pedestrian. Everything else in the copy is the log's own bytes. Prints, per log and
pooled, the share of frames whose unsafe flag is the original's and the recall of the
original's unsafe frames. The copies are written with the public `mcap` writer to a
temporary directory and removed. Needs mcap, mcap-protobuf-support, numpy, scipy.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile

import numpy as np
from scipy import ndimage
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import mcap_copy  # noqa: E402

PEDESTRIAN = 12
WAYS = ("dilate", "erode", "down", "up")
SEMANTIC = "/camera/semantic"


def nearest_other(classes, ped):
    """Each pixel's class, pedestrian pixels taking their nearest non-pedestrian's."""
    idx = ndimage.distance_transform_edt(ped, return_distances=False, return_indices=True)
    return classes[idx[0], idx[1]]


def perturb(classes, way):
    """The map with its pedestrians changed one of the WAYS ("none": as it is)."""
    ped = classes == PEDESTRIAN
    if way == "none" or not ped.any():
        return classes
    out = classes.copy()
    if way == "dilate":
        out[ndimage.binary_dilation(ped, structure=np.ones((3, 3)))] = PEDESTRIAN
    elif way == "erode":
        lost = ped & ~ndimage.binary_erosion(ped, structure=np.ones((3, 3)))
        out[lost] = nearest_other(classes, ped)[lost]
    else:
        moved = np.zeros_like(ped)
        if way == "down":
            moved[1:] = ped[:-1]
        else:
            moved[:-1] = ped[1:]
        out[ped] = nearest_other(classes, ped)[ped]
        out[moved] = PEDESTRIAN
    return out


def rewrite(src, dst, way):
    """Copies src to dst with every semantic map perturbed."""
    decoders = DecoderFactory()
    decoder = None

    def edit(schema, channel, message):
        nonlocal decoder
        if channel.topic != SEMANTIC:
            return None
        if decoder is None:
            decoder = decoders.decoder_for(channel.message_encoding, schema)
        image = decoder(message.data)
        if len(image.data) != image.width * image.height:
            sys.exit(f"{src}: {SEMANTIC}: expected one byte a pixel, found {len(image.data)} bytes "
                     f"for {image.width}x{image.height}")
        classes = np.frombuffer(image.data, dtype=np.uint8).reshape(image.height, image.width)
        image.data = perturb(classes, way).tobytes()
        return image.SerializeToString()

    mcap_copy.copy(src, dst, edit, library="harl flag_sensitivity")


def flags(harl, log, out):
    subprocess.run([harl, "label", log, "-o", out], check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    with open(out, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        return [m.unsafe for _, _, _, m in reader.iter_decoded_messages(topics=["/harl/reward"])]


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--harl", required=True)
    p.add_argument("--json")
    p.add_argument("logs", nargs="+")
    a = p.parse_args()
    result = {"logs": {}, "pooled": {}}
    pooled = {w: [0, 0, 0] for w in WAYS}  # same, found, frames
    truth_unsafe = 0
    with tempfile.TemporaryDirectory() as tmp:
        for log in a.logs:
            name = os.path.basename(log)
            truth = flags(a.harl, log, os.path.join(tmp, "truth.mcap"))
            n, tu = len(truth), sum(truth)
            truth_unsafe += tu
            row = {"frames": n, "unsafe": tu}
            for way in WAYS:
                copy = os.path.join(tmp, f"{way}.mcap")
                rewrite(log, copy, way)
                got = flags(a.harl, copy, os.path.join(tmp, f"{way}-labelled.mcap"))
                if len(got) != n:
                    sys.exit(f"{name}: {way}: expected {n} labels, found {len(got)}")
                same = sum(x == y for x, y in zip(truth, got))
                found = sum(x and y for x, y in zip(truth, got))
                pooled[way][0] += same
                pooled[way][1] += found
                pooled[way][2] += n
                row[way] = {"agreement": same / n, "recall": found / tu if tu else None, "unsafe": sum(got)}
            result["logs"][name] = row
            print(name, f"{n} frames, {tu} unsafe;",
                  "; ".join(f"{w} {row[w]['agreement']:.1%} (recall {row[w]['recall'] or 0:.1%})" for w in WAYS))
    for way in WAYS:
        same, found, n = pooled[way]
        result["pooled"][way] = {"agreement": same / n, "recall": found / truth_unsafe if truth_unsafe else None}
    print("pooled", "; ".join(
        f"{w} {result['pooled'][w]['agreement']:.1%} (recall {result['pooled'][w]['recall'] or 0:.1%})" for w in WAYS))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(result, f, indent=1)


if __name__ == "__main__":
    main()
