#!/usr/bin/env python3
"""CI check of `harl label --annotate` with the public Python mcap reader.

    python3 tests/python/check_annotations.py HARL_BINARY

Labels the fixture logs and a simulated one with `--annotate --write-semantic`, and for
every labelled frame checks `/harl/annotations` against an independent reading of the
map harl used (`/harl/semantic`): the pedestrian blobs (8-connected, at least 12 pixels,
scipy.ndimage.label) with their boxes scaled to the camera image's pixels and coloured by
level (README "Overlays"); the probe band under each; a vehicle box for each vehicle
component of at least 1% of the map exactly when F_c is at its occluded level; the text
line with c_t and the reward. Relabelling the output without the flags drops the old
overlays and maps. The messages decode both through the schema the log embeds
and through the published foxglove_schemas_protobuf classes. Exit 0, or 1 naming what
differs.
"""

import os
import struct
import subprocess
import sys
import tempfile

import numpy as np
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from scipy import ndimage

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
PEDESTRIAN, ROAD, SIDEWALK, CROSSING = {12}, {1, 24, 27}, {2}, {27}
VEHICLE = {14, 15, 16, 17, 18, 19}
MIN_BLOB, PROBE_ROWS = 12, 10
COLORS = {"road": (1.0, 0.15, 0.15), "crossing": (1.0, 0.55, 0.0), "sidewalk": (0.2, 0.85, 0.3)}
BAND, VEHICLE_COLOR = (0.0, 0.75, 1.0), (0.85, 0.25, 1.0)
EIGHT = np.ones((3, 3), dtype=int)


def image_size(msg):
    if hasattr(msg, "width") and msg.width:
        return msg.width, msg.height
    data = bytes(msg.data)
    if data[:8] == b"\x89PNG\r\n\x1a\n":
        return struct.unpack(">II", data[16:24])
    i = 2  # jpeg: walk the markers to a start-of-frame
    while i < len(data):
        marker, length = data[i + 1], struct.unpack(">H", data[i + 2:i + 4])[0]
        if marker in (0xC0, 0xC1, 0xC2):
            h, w = struct.unpack(">HH", data[i + 5:i + 9])
            return w, h
        i += 2 + length
    raise ValueError("unknown image format")


def level(m, top, bottom, left, right):
    n = m.shape[0]
    if bottom == n - 1:
        return "road"
    band = m[bottom + 1:min(bottom + PROBE_ROWS, n - 1) + 1, left:right + 1]
    road = int(np.isin(band, list(ROAD)).sum())
    side = int(np.isin(band, list(SIDEWALK)).sum())
    cross = int(np.isin(band, list(CROSSING)).sum())
    if road <= side:
        return "sidewalk"
    return "crossing" if 2 * cross > max(road, cross) else "road"


def boxes_of(mask, min_pixels):
    labels, count = ndimage.label(mask, structure=EIGHT)
    out = []
    for i, sl in enumerate(ndimage.find_objects(labels), start=1):
        pixels = int((labels[sl] == i).sum())
        if pixels >= min_pixels:
            out.append((pixels, sl[0].start, sl[0].stop - 1, sl[1].start, sl[1].stop - 1))
    return out


def rect(top, bottom, left, right, sx, sy):
    x0, y0, x1, y1 = left * sx, top * sy, (right + 1) * sx, (bottom + 1) * sy
    return ((x0, y0), (x1, y0), (x1, y1), (x0, y1))


def near(a, b):
    return all(abs(p - q) < 1e-6 for pa, pb in zip(a, b) for p, q in zip(pa, pb)) and len(a) == len(b)


def check(log, harl, tmp, fails):
    out = os.path.join(tmp, "labelled-" + os.path.basename(log))
    subprocess.run([harl, "label", log, "-o", out, "--annotate", "--write-semantic", "--quiet"], check=True)
    cameras, maps, labels, notes = {}, {}, {}, {}
    schema_names = set()
    with open(out, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, m, msg in reader.iter_decoded_messages(
                topics=["/camera/image", "/harl/semantic", "/harl/reward", "/harl/annotations"]):
            if channel.topic == "/camera/image":
                cameras[m.log_time] = image_size(msg)
            elif channel.topic == "/harl/semantic":
                maps[m.log_time] = np.frombuffer(bytes(msg.data), np.uint8).reshape(msg.height, msg.width)
            elif channel.topic == "/harl/reward":
                labels[m.log_time] = msg
            else:
                schema_names.add(schema.name)
                published = ImageAnnotations()
                published.ParseFromString(m.data)
                if published != ImageAnnotations.FromString(msg.SerializeToString()):
                    fails.append(f"{log} {m.log_time}: the published class reads another message")
                notes[m.log_time] = (published, len(m.data))
    name = os.path.basename(log)
    if schema_names != {"foxglove.ImageAnnotations"}:
        fails.append(f"{name}: schema {schema_names}")
    if sorted(notes) != sorted(labels) or not labels:
        fails.append(f"{name}: {len(notes)} annotation messages for {len(labels)} labels")
        return 0, 0
    boxes = largest = 0
    for t, label in labels.items():
        a, size = notes[t]
        largest = max(largest, size)
        m = maps[t]
        n = m.shape[0]
        w, h = cameras[t]
        sx, sy = w / n, h / n
        want = []
        for _, top, bottom, left, right in boxes_of(np.isin(m, list(PEDESTRIAN)), MIN_BLOB):
            lv = level(m, top, bottom, left, right)
            want.append((COLORS[lv], rect(top, bottom, left, right, sx, sy), 2.0))
            if bottom < n - 1:
                want.append((BAND, rect(bottom + 1, min(bottom + PROBE_ROWS, n - 1), left, right, sx, sy), 1.0))
        if abs(label.risk_crossing - 0.5) < 1e-9:
            vehicles = sorted(boxes_of(np.isin(m, list(VEHICLE)), int(np.ceil(0.01 * n * n))), reverse=True)[:8]
            for _, top, bottom, left, right in vehicles:
                want.append((VEHICLE_COLOR, rect(top, bottom, left, right, sx, sy), 2.0))
        got = [((p.outline_color.r, p.outline_color.g, p.outline_color.b),
                tuple((q.x, q.y) for q in p.points), p.thickness) for p in a.points]
        key = lambda b: (b[0], b[1][0], b[2])
        unmatched = [b for b in want if not any(b[0] == g[0] and b[2] == g[2] and near(b[1], g[1]) for g in got)]
        if unmatched or len(got) != len(want):
            fails.append(f"{name} {t}: boxes {sorted(got, key=key)} against {sorted(want, key=key)}")
        if any(p.type != 2 for p in a.points):  # LINE_LOOP
            fails.append(f"{name} {t}: a shape that is not a line loop")
        text = a.texts[-1].text if a.texts else ""
        if not text.startswith(f"c_t {int(label.unsafe)} | P {label.risk_probability:.3f}") or \
                f"R {label.reward:.3f}" not in text:
            fails.append(f"{name} {t}: text {text!r}")
        stamps = {a.timestamp.ToNanoseconds()} | {p.timestamp.ToNanoseconds() for p in a.points}
        if stamps != {t}:
            fails.append(f"{name} {t}: timestamps {stamps}")
        boxes += len(want)
    again = os.path.join(tmp, "relabelled-" + os.path.basename(log))
    subprocess.run([harl, "label", out, "-o", again, "--quiet"], check=True)
    with open(again, "rb") as f:
        topics = {c.topic for c in make_reader(f).get_summary().channels.values()}
    if topics & {"/harl/annotations", "/harl/semantic"} or "/harl/reward" not in topics:
        fails.append(f"{name}: relabelled without --annotate, the log has {sorted(topics)}")
    return boxes, largest


def main():
    harl = sys.argv[1]
    fails = []
    with tempfile.TemporaryDirectory() as tmp:
        sim = os.path.join(tmp, "sim.mcap")
        subprocess.run([harl, "simulate", "-o", sim, "--episodes", "3", "--seed", "5", "--traffic", "high",
                        "--occlusion", "full"], check=True, stdout=subprocess.DEVNULL)
        for log in [os.path.join(ROOT, "fixtures", "crossing.mcap"), os.path.join(ROOT, "fixtures", "variants.mcap"),
                    sim]:
            boxes, largest = check(log, harl, tmp, fails)
            print(f"{os.path.basename(log)}: {boxes} shapes checked, largest message {largest} B")
    for f in fails[:20]:
        print("FAIL", f)
    sys.exit(1 if fails else 0)


if __name__ == "__main__":
    main()
