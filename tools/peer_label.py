#!/usr/bin/env python3
"""The Python peer of `harl label`: what a user would write with the public `mcap`
reader, numpy and scipy instead of running harl.

    python3 tools/peer_label.py IN.mcap [--out labels.jsonl]

Prints one JSON line of run statistics (frames, seconds, frames_per_s, peak_rss_mib).
With --out, writes one JSON object per labelled frame: every harl.v1.RewardLabel field
(timestamp as {"seconds", "nanos"}), plus log_time_ns; optional fields are null when
absent.

It follows METHOD.md with harl's documented interpretations, default configuration
only, ground-truth semantic maps only (no UNet). Importable: `label_file(path)` returns
the labels as dicts (tests/python/check_output.py compares harl's output with them);
`label_file(path, sink=f)` hands each label to f instead of keeping it.

The log is streamed in log_time order; a camera frame is labelled once every message
up to frame time + 0.5 s (the widest matching window) has been read, so memory holds
about one second of messages, not the whole log. The command line writes each label as
it is made (or only counts it, without --out), so its memory does not grow with the log.

Written as a competent numpy/scipy user would for speed: messages in log_time order
from the mcap package's own chunk reading merged on a heapq of plain tuples (see
iter_messages), one decoder per channel (json.loads, mcap_protobuf's class generated
from the schema), a semantic map decoded only when a frame uses it, class counts with
np.count_nonzero, pedestrian blobs with scipy.ndimage.label + find_objects on the
mask's bounding box only. Nothing runs per pixel in Python but the png Average and
Paeth filters (sequential by nature; only png semantic maps use them).
"""

import argparse
import bisect
import contextlib
import heapq
import io
import json
import math
import os
import resource
import struct
import sys
import tempfile
import time
import zlib
from collections import deque

import numpy as np
from scipy import ndimage
from mcap.data_stream import ReadDataStream
from mcap.decoder import DecoderFactory as McapDecoderFactory
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory

# Defaults from METHOD.md / INTERFACE.md.
TOPICS = {
    "camera": "/camera/image",
    "semantic": "/camera/semantic",
    "calibration": "/camera/calibration",
    "speed": "/vehicle/speed",
    "accel": "/imu",
    "action": "/vehicle/control",
    "collision": "/sim/collision",
    "distance": "/sim/pedestrian_distance",
}
FIELDS = {"speed": "speed_mps", "accel": "linear_acceleration.x", "action": "action",
          "collision": "collided", "distance": "distance_m"}
MAP_SIZE = 224
MATCH_TOLERANCE_NS = 50_000_000  # match_tolerance_s = 0.05
SAMPLE_WINDOW_NS = 500_000_000  # speed / accel samples within 0.5 s
SINGLE_FRAME_DT_S = 0.1
PEDESTRIAN = [12]
ROAD_SURFACE = [1, 24, 27]
SIDEWALK = [2]
CROSSING = [27]
VEHICLE = [14, 15, 16, 17, 18, 19]
MIN_BLOB_PIXELS = 12
SURFACE_PROBE_ROWS = 10
MIN_CROSSING_PIXELS = 50
OCCLUSION_FRACTION = 0.05
HISTORY_BANK, HISTORY_LOOKBACK = 10, 1
NONE, LOW, MEDIUM, HIGH = 0.0, 0.1, 0.5, 1.0
SIGMOID_GAIN, SIGMOID_OFFSET, PSI = 6.0, 0.75, 0.75
PEDESTRIAN_HEIGHT_M = 1.7
DEFAULT_FOCAL_PX, DEFAULT_FOCAL_HEIGHT = 112.0, 224  # focal length at 224 px image height
UNSEEN_HAZARD_DISTANCE_M = 15.0
ZETA, ETA, EPS, MU, XI = 0.1, 10.0, 1.0, 0.05, 0.5

EIGHT_CONNECTED = np.ones((3, 3), dtype=bool)


class PeerError(Exception):
    """Bad or unsupported input (the peer's equivalent of harl's exit status 3)."""


class JsonDecoderFactory(McapDecoderFactory):
    """Decodes `json` channels (the mcap package ships no JSON decoder)."""

    def decoder_for(self, message_encoding, schema):
        if message_encoding != "json":
            return None
        return json.loads


def field(obj, names):
    """Reads a field path (a dotted path split into names) from a decoded JSON dict or
    protobuf message."""
    for name in names:
        obj = obj[name] if isinstance(obj, dict) else getattr(obj, name)
    return obj


# ------------------------------------------------------------------ reading
def iter_messages(f, topics):
    """(schema, channel, message) of `topics` in log_time order, exactly as the public
    reader's `make_reader(f).iter_messages(topics=topics)` yields them (ties in file
    order), with the same lazy chunk-by-chunk reading (memory: the chunks whose time
    ranges overlap). It merges with plain (log_time, chunk offset, index) tuples on a
    heapq instead of the reader's queue, whose Python-level comparisons of wrapper
    objects cost more than the rest of the reading."""
    reader = make_reader(f)
    summary = reader.get_summary()
    if summary is None or len(summary.chunk_indexes) == 0:
        yield from reader.iter_messages(topics=topics)  # unindexed: the reader's linear scan
        return
    channels, schemas = summary.channels, summary.schemas
    heap = []
    for ci in summary.chunk_indexes:  # chunks that may hold `topics`, as the reader picks them
        if not ci.message_index_offsets or any(channels[c].topic in topics for c in ci.message_index_offsets):
            heap.append((ci.message_start_time, ci.chunk_start_offset, -1, None))
    heapq.heapify(heap)
    wanted = {}  # channel id -> (schema, channel), or None for other topics
    while heap:
        t, offset, index, item = heapq.heappop(heap)
        if index >= 0:
            yield item
            continue
        f.seek(offset + 1 + 8, io.SEEK_SET)  # opcode, record length
        for index, record in enumerate(breakup_chunk(Chunk.read(ReadDataStream(f)))):
            if not isinstance(record, Message):
                continue
            sc = wanted.get(record.channel_id, False)
            if sc is False:
                ch = channels[record.channel_id]
                sc = wanted[record.channel_id] = None if ch.topic not in topics else (
                    None if ch.schema_id == 0 else schemas[ch.schema_id], ch)
            if sc is not None:
                heapq.heappush(heap, (record.log_time, offset, index, (sc[0], sc[1], record)))


# ------------------------------------------------------------------ images
def decode_png(data):
    """Decodes an 8-bit, non-interlaced grey (colour type 0) png to an HxW uint8 array."""
    if data[:8] != b"\x89PNG\r\n\x1a\n":
        raise PeerError("semantic png: bad signature")
    pos, idat, ihdr = 8, [], None
    while pos + 8 <= len(data):
        length, tag = struct.unpack_from(">I4s", data, pos)
        body = data[pos + 8:pos + 8 + length]
        pos += 12 + length
        if tag == b"IHDR":
            ihdr = struct.unpack(">IIBBBBB", body)
        elif tag == b"IDAT":
            idat.append(body)
        elif tag == b"IEND":
            break
    if ihdr is None:
        raise PeerError("semantic png: no IHDR")
    w, h, depth, colour, _, _, interlace = ihdr
    if depth != 8 or colour != 0 or interlace != 0:
        raise PeerError(f"semantic png: need 8-bit grey non-interlaced, got depth {depth} colour type {colour}")
    raw = zlib.decompress(b"".join(idat))
    if len(raw) < h * (w + 1):
        raise PeerError(f"semantic png: {len(raw)} bytes of pixel data, expected {h * (w + 1)}")
    rows = np.frombuffer(raw, np.uint8, count=h * (w + 1)).reshape(h, w + 1)
    out = np.zeros((h, w), np.uint8)
    prior = np.zeros(w, np.uint8)
    for r in range(h):
        ftype, f = rows[r, 0], rows[r, 1:]
        if ftype == 0:
            cur = f.copy()
        elif ftype == 1:  # Sub: running sum modulo 256
            cur = np.cumsum(f, dtype=np.uint8)
        elif ftype == 2:  # Up
            cur = f + prior
        elif ftype in (3, 4):  # Average, Paeth: sequential along the row
            fl, pl, cl = f.tolist(), prior.tolist(), [0] * w
            for i in range(w):
                a = cl[i - 1] if i else 0
                b = pl[i]
                if ftype == 3:
                    cl[i] = (fl[i] + (a + b) // 2) & 0xFF
                else:
                    c = pl[i - 1] if i else 0
                    p = a + b - c
                    pa, pb, pc = abs(p - a), abs(p - b), abs(p - c)
                    pred = a if pa <= pb and pa <= pc else (b if pb <= pc else c)
                    cl[i] = (fl[i] + pred) & 0xFF
            cur = np.array(cl, np.uint8)
        else:
            raise PeerError(f"semantic png: bad filter type {ftype} in row {r}")
        out[r] = cur
        prior = cur
    return out


def semantic_array(schema_name, msg):
    """Class-id map of a semantic message, resized to MAP_SIZE x MAP_SIZE."""
    if schema_name == "foxglove.RawImage":
        if msg.encoding not in ("mono8", "8UC1"):
            raise PeerError(f"semantic RawImage encoding {msg.encoding!r}, expected mono8")
        h, w, step = msg.height, msg.width, msg.step
        if step < w or len(msg.data) < h * step:
            raise PeerError(f"semantic RawImage data is {len(msg.data)} bytes, expected height*step = {h * step}")
        a = np.frombuffer(msg.data, np.uint8, count=h * step).reshape(h, step)[:, :w]
    elif schema_name == "foxglove.CompressedImage":
        if msg.format.lower() != "png":
            raise PeerError(f"semantic CompressedImage format {msg.format!r}, expected png")
        a = decode_png(msg.data)
    else:
        raise PeerError(f"semantic schema {schema_name!r} not supported")
    h, w = a.shape
    if (h, w) != (MAP_SIZE, MAP_SIZE):  # nearest neighbour: src = floor(dst * src_size / 224)
        ys = np.arange(MAP_SIZE) * h // MAP_SIZE
        xs = np.arange(MAP_SIZE) * w // MAP_SIZE
        a = a[ys][:, xs]
    return a


# ------------------------------------------------------------------- risk
class Tracker:
    """The memory bank M = [m0..m9] (METHOD.md section 3, F_h)."""

    def __init__(self):
        self.bank = [False] * HISTORY_BANK

    def update(self, m0):
        self.bank = [m0] + self.bank[:-1]
        return MEDIUM if not m0 and any(self.bank[1:1 + HISTORY_LOOKBACK]) else NONE


def class_runs(classes):
    """The distinct class ids as runs (first, last) of consecutive ids."""
    runs = []
    for c in sorted(set(classes)):
        if runs and c == runs[-1][1] + 1:
            runs[-1][1] = c
        else:
            runs.append([c, c])
    return [tuple(r) for r in runs]


def class_mask(sem, runs):
    """Boolean map of the pixels whose class is in `runs` (from class_runs)."""
    mask = np.zeros(sem.shape, bool) if not runs else None
    for lo, hi in runs:
        m = sem == lo if lo == hi else (sem >= lo) & (sem <= hi)
        mask = m if mask is None else mask | m
    return mask


def class_count(sem, runs):
    """Number of pixels whose class is in `runs` (from class_runs): one pass per run."""
    return sum(np.count_nonzero(sem == lo if lo == hi else (sem >= lo) & (sem <= hi)) for lo, hi in runs)


PEDESTRIAN_RUNS, CROSSING_RUNS, VEHICLE_RUNS = map(class_runs, (PEDESTRIAN, CROSSING, VEHICLE))
# Per class: (is road surface) - (is sidewalk); summed over a band, road px - sidewalk px.
ROAD_MINUS_SIDEWALK = np.isin(np.arange(256), ROAD_SURFACE).astype(np.int32) - np.isin(np.arange(256), SIDEWALK)


def blobs(sem):
    """(top, lowest, on_road) of every pedestrian blob with >= MIN_BLOB_PIXELS pixels."""
    mask = class_mask(sem, PEDESTRIAN_RUNS)
    if not mask.any():
        return []
    rows = np.flatnonzero(mask.any(axis=1))
    r0 = int(rows[0])
    mask = mask[r0:rows[-1] + 1]
    cols = np.flatnonzero(mask.any(axis=0))
    c0 = int(cols[0])
    # Blobs lie inside the mask's bounding box: label that crop only.
    labels, n = ndimage.label(mask[:, c0:cols[-1] + 1], structure=EIGHT_CONNECTED)
    sizes = np.bincount(labels.ravel())
    out = []
    for k, sl in enumerate(ndimage.find_objects(labels), start=1):
        if sizes[k] < MIN_BLOB_PIXELS:
            continue
        top, lowest = r0 + sl[0].start, r0 + sl[0].stop - 1
        if lowest == MAP_SIZE - 1:
            on_road = True  # no band left: right in front of the car
        else:
            band = sem[lowest + 1:lowest + 1 + SURFACE_PROBE_ROWS, c0 + sl[1].start:c0 + sl[1].stop]
            on_road = ROAD_MINUS_SIDEWALK[band].sum() > 0  # more road surface than sidewalk px
        out.append((top, lowest, bool(on_road)))
    return out


def crossing_factor(sem):
    if class_count(sem, CROSSING_RUNS) < MIN_CROSSING_PIXELS:
        return NONE
    occluded = class_count(sem, VEHICLE_RUNS) >= OCCLUSION_FRACTION * sem.size
    return MEDIUM if occluded else LOW


# -------------------------------------------------------------- matching
class Samples:
    """Time-sorted (log_time, value) pairs of one scalar channel."""

    def __init__(self):
        self.t, self.v = [], []

    def add(self, t, v):
        self.t.append(t)
        self.v.append(v)

    def prune(self, before):
        """Drops samples older than `before` (no later frame can use them)."""
        k = bisect.bisect_left(self.t, before)
        if k:
            del self.t[:k], self.v[:k]

    def interpolate(self, t):
        """Linear interpolation between the latest sample <= t and the earliest >= t,
        each usable within SAMPLE_WINDOW_NS; None when neither is."""
        i = bisect.bisect_right(self.t, t) - 1  # latest <= t
        j = bisect.bisect_left(self.t, t)  # earliest >= t
        b = i if i >= 0 and t - self.t[i] <= SAMPLE_WINDOW_NS else None
        a = j if j < len(self.t) and self.t[j] - t <= SAMPLE_WINDOW_NS else None
        if b is not None and a is not None and self.t[a] != self.t[b]:
            tb, ta = self.t[b], self.t[a]
            return self.v[b] + (self.v[a] - self.v[b]) * ((t - tb) / (ta - tb))
        if b is not None:
            return self.v[b]
        if a is not None:
            return self.v[a]
        return None

    def nearest(self, t):
        """Value of the sample nearest to t within MATCH_TOLERANCE_NS (ties: the earlier)."""
        best = None
        lo = bisect.bisect_left(self.t, t - MATCH_TOLERANCE_NS)
        hi = bisect.bisect_right(self.t, t + MATCH_TOLERANCE_NS)
        for k in range(lo, hi):
            if best is None or abs(self.t[k] - t) < abs(self.t[best] - t):
                best = k
        return None if best is None else self.v[best]

    def any_within(self, t, pred):
        lo = bisect.bisect_left(self.t, t - MATCH_TOLERANCE_NS)
        hi = bisect.bisect_right(self.t, t + MATCH_TOLERANCE_NS)
        return any(pred(self.v[k]) for k in range(lo, hi))


# ---------------------------------------------------------------- labeller
class Labeller:
    def __init__(self, sink=None):
        self.tracker = Tracker()
        self.scalars = {role: Samples() for role in FIELDS}
        self.semantic = Samples()  # values: (schema name, decoder, raw bytes)
        self.calibration = []  # (log_time, focal length at MAP_SIZE rows)
        self.pending = deque()  # [log_time, dt_s or None] of frames not labelled yet
        self.last_frame = None
        self.frames = 0
        self.skipped_no_map = 0
        self.skipped_no_sample = 0
        self.labelled = 0
        self.labels = []
        self.sink = self.labels.append if sink is None else sink

    def camera(self, t):
        self.frames += 1
        if self.last_frame is None:
            self.pending.append([t, None])  # first frame: dt is the time to the next frame
        else:
            dt = (t - self.last_frame) / 1e9
            if self.frames == 2:
                self.pending[0][1] = dt  # the first frame waits (unlabelled) for this
            self.pending.append([t, dt])
        self.last_frame = t

    def flush(self, now=None):
        """Labels pending frames whose matching windows are complete (all if now is None)."""
        while self.pending:
            t, dt = self.pending[0]
            if now is not None and (now <= t + SAMPLE_WINDOW_NS or dt is None):
                return
            self.pending.popleft()
            self.label(t, SINGLE_FRAME_DT_S if dt is None else dt)

    def label(self, t, dt):
        for s in self.scalars.values():
            s.prune(t - SAMPLE_WINDOW_NS)
        self.semantic.prune(t - MATCH_TOLERANCE_NS)
        sem = self.semantic.nearest(t)
        if sem is None:
            self.skipped_no_map += 1
            return  # no map: no label, tracker untouched
        schema_name, decoder, data = sem
        try:
            msg = decoder(data)
        except Exception as e:
            raise PeerError(f"{TOPICS['semantic']} near log_time {t}: cannot decode {schema_name}: {e}") from e
        try:
            sem = semantic_array(schema_name, msg)
        except PeerError as e:
            raise PeerError(f"{TOPICS['semantic']} message matched to the frame at log_time {t}: {e}") from e
        found = blobs(sem)
        f_h = self.tracker.update(bool(found))
        v = self.scalars["speed"].interpolate(t)
        a = self.scalars["accel"].interpolate(t)
        if v is None or a is None:
            self.skipped_no_sample += 1
            return  # tracker already updated on this map

        f_p = max((HIGH if on_road else LOW for _, _, on_road in found), default=NONE)
        f_c = crossing_factor(sem)
        total = f_p + f_c + f_h
        p = 1.0 / (1.0 + math.exp(-SIGMOID_GAIN * (total - SIGMOID_OFFSET)))
        unsafe = p > PSI

        while len(self.calibration) > 1 and self.calibration[1][0] <= t:
            self.calibration.pop(0)
        if self.calibration and self.calibration[0][0] <= t:
            focal = self.calibration[0][1]
        else:
            focal = DEFAULT_FOCAL_PX * MAP_SIZE / DEFAULT_FOCAL_HEIGHT
        d = None
        if found:
            road = [b for b in found if b[2]] or found
            d = min(PEDESTRIAN_HEIGHT_M * focal / (lowest - top + 1) for top, lowest, _ in road)
        measured = self.scalars["distance"].nearest(t)
        if measured is not None:
            d = float(measured)
        if self.scalars["collision"].any_within(t, lambda c: c is True or c == 1):
            d = 0.0

        d_safe = d if d is not None else (UNSEEN_HAZARD_DISTANCE_M if unsafe else None)
        if d_safe is None or not unsafe:
            safety = 0.0
        else:
            safety = -(ZETA * v * v / (d_safe + EPS) + ETA * (1.0 if d_safe == 0 else 0.0))
        efficiency = MU * v * (0.0 if unsafe else 1.0)
        smoothness = -XI * (a * dt) ** 2
        action = self.scalars["action"].nearest(t)
        self.labelled += 1
        self.sink({
            "log_time_ns": t,
            "timestamp": {"seconds": t // 1_000_000_000, "nanos": t % 1_000_000_000},
            "reward": safety + efficiency + smoothness,
            "safety": safety,
            "efficiency": efficiency,
            "smoothness": smoothness,
            "unsafe": bool(unsafe),
            "risk_probability": p,
            "risk_total": total,
            "risk_pedestrian": f_p,
            "risk_crossing": f_c,
            "risk_history": f_h,
            "speed_mps": float(v),
            "acceleration_mps2": float(a),
            "dt_s": dt,
            "pedestrian_distance_m": d,
            "action": None if action is None else float(action),
        })


def label_file(path, sink=None):
    """Labels one log; returns (labels, stats). Raises PeerError on bad input. With
    sink, each label is passed to sink(label) as it is made and labels is empty."""
    by_topic = {topic: role for role, topic in TOPICS.items()}
    paths = {role: tuple(name.split(".")) for role, name in FIELDS.items()}
    factories = [ProtobufDecoderFactory(), JsonDecoderFactory()]
    handlers = {}  # channel id -> (scalar Samples or None, role, decoder, field path)
    lab = Labeller(sink)
    pending = lab.pending
    seen = set()
    last_time = -1
    start = time.perf_counter()
    try:
        with open(path, "rb") as f:
            for schema, channel, message in iter_messages(f, list(TOPICS.values())):
                t = message.log_time
                if t < last_time:
                    raise PeerError(f"{path}: reader returned messages out of log_time order")
                last_time = t
                if pending and t > pending[0][0] + SAMPLE_WINDOW_NS:
                    lab.flush(t)
                handler = handlers.get(channel.id)
                if handler is None:
                    role = by_topic[channel.topic]
                    seen.add(role)
                    decoder = None
                    if role != "camera":
                        for fac in factories:
                            decoder = fac.decoder_for(channel.message_encoding, schema)
                            if decoder is not None:
                                break
                        if decoder is None:
                            raise PeerError(f"{path}: {channel.topic}: no decoder for {channel.message_encoding}")
                    handler = handlers[channel.id] = (lab.scalars.get(role), role, decoder, paths.get(role))
                samples, role, decoder, names = handler
                if samples is not None:
                    try:
                        value = field(decoder(message.data), names)
                    except Exception as e:
                        raise PeerError(f"{path}: {channel.topic} message at log_time {t}: cannot decode "
                                        f"field {FIELDS[role]}: {type(e).__name__}: {e}") from e
                    samples.t.append(t)
                    samples.v.append(value)
                elif role == "camera":
                    lab.camera(t)
                elif role == "semantic":  # decoded only if a frame uses it
                    lab.semantic.add(t, (schema.name if schema else "", decoder, message.data))
                else:  # calibration
                    try:
                        msg = decoder(message.data)
                        if msg.height > 0 and len(msg.K) == 9:
                            lab.calibration.append((t, msg.K[4] * MAP_SIZE / msg.height))
                    except Exception as e:
                        raise PeerError(f"{path}: {channel.topic} message at log_time {t}: cannot decode "
                                        f"field K: {type(e).__name__}: {e}") from e
            for role in ("camera", "semantic", "speed", "accel"):
                if role not in seen:
                    raise PeerError(f"{path}: no messages on {TOPICS[role]}")
            lab.flush(None)
    except PeerError as e:
        if not str(e).startswith(path):
            raise PeerError(f"{path}: {e}") from e
        raise
    except Exception as e:  # the mcap reader's errors: truncated, corrupt, not an MCAP file
        raise PeerError(f"{path}: unreadable log: {type(e).__name__}: {e}") from e
    seconds = time.perf_counter() - start
    stats = {
        "frames": lab.frames,
        "seconds": seconds,
        "frames_per_s": lab.frames / seconds if seconds > 0 else None,
        "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
        "labelled": lab.labelled,
        "skipped_no_map": lab.skipped_no_map,
        "skipped_no_sample": lab.skipped_no_sample,
    }
    return lab.labels, stats


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("input", help="input MCAP log")
    ap.add_argument("--out", help="write one JSON label per labelled frame here")
    args = ap.parse_args(argv)
    # Each label is written (or, without --out, only counted) as it is made; the file
    # takes its name only once the whole log is labelled.
    out = None
    if args.out:
        out = tempfile.NamedTemporaryFile("w", dir=os.path.dirname(os.path.abspath(args.out)),
                                          prefix=".peer_label.", suffix=".tmp", delete=False)
    try:
        with out if out else contextlib.nullcontext():
            sink = (lambda lab: out.write(json.dumps(lab) + "\n")) if out else (lambda lab: None)
            _, stats = label_file(args.input, sink=sink)
    except BaseException as e:
        if out:
            os.unlink(out.name)
        if isinstance(e, PeerError):
            print(f"peer_label: {e}", file=sys.stderr)
            return 3
        raise
    if out:
        os.replace(out.name, args.out)
    print(json.dumps(stats))
    return 0


if __name__ == "__main__":
    sys.exit(main())
