#!/usr/bin/env python3
"""onnxruntime beside harl: bare inference speed, and argmax agreement with harl's maps.

    python3 tools/ort_peer.py bench MODEL.onnx [--threads N] [--frames N]
        one onnxruntime session with N intra-op threads, batch 1, on a fixed input;
        prints {"frames_per_s": ...} as JSON.
    python3 tools/ort_peer.py agree MODEL.onnx IN.mcap LABELLED.mcap [--min 0.999]
        preprocesses IN's camera frames as harl documents (BT.601 luma rounded to 8 bits,
        bilinear resize with half-pixel centres, x / 255, (x - 0.449) / 0.226), runs
        onnxruntime, and compares the per-pixel argmax with the /harl/semantic maps harl
        wrote (`harl label --model MODEL --prefer-model --write-semantic`). Exits 1 when
        less than --min of the pixels agree.
"""

import argparse
import json
import os
import sys
import time

import numpy as np
import onnxruntime as ort
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from peer_label import decode_png  # noqa: E402

MEAN, STD, SIZE = 0.449, 0.226, 224


def session(model, threads):
    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    return ort.InferenceSession(model, so, providers=["CPUExecutionProvider"])


def grey(msg):
    """The luma plane of a foxglove image message."""
    if hasattr(msg, "format"):
        return decode_png(msg.data).astype(np.float64)
    h, w, step = msg.height, msg.width, msg.step
    raw = np.frombuffer(msg.data, dtype=np.uint8)[: step * h].reshape(h, step)
    if msg.encoding == "mono8":
        return raw[:, :w].astype(np.float64)
    px = raw[:, : 3 * w].reshape(h, w, 3).astype(np.float64)
    if msg.encoding == "bgr8":
        px = px[:, :, ::-1]
    return np.floor(px @ np.array([0.299, 0.587, 0.114]) + 0.5)


def resize(img, size):
    """Bilinear, half-pixel centres, clamped at the edges (as harl)."""
    h, w = img.shape

    def taps(src):
        s = np.maximum((np.arange(size) + 0.5) * (src / size) - 0.5, 0.0)
        i0 = np.minimum(np.floor(s).astype(int), src - 1)
        i1 = np.minimum(i0 + 1, src - 1)
        return i0, i1, (s - i0)

    y0, y1, fy = taps(h)
    x0, x1, fx = taps(w)
    top = img[y0][:, x0] * (1 - fx) + img[y0][:, x1] * fx
    bottom = img[y1][:, x0] * (1 - fx) + img[y1][:, x1] * fx
    return top * (1 - fy)[:, None] + bottom * fy[:, None]


def preprocess(msg):
    x = resize(grey(msg), SIZE) / 255.0
    return ((x - MEAN) / STD).astype(np.float32)[None, None]


def bench(args):
    s = session(args.model, args.threads)
    x = np.random.default_rng(0).normal(size=(1, 1, SIZE, SIZE)).astype(np.float32)
    name = s.get_inputs()[0].name
    for _ in range(2):
        s.run(None, {name: x})
    t = time.perf_counter()
    for _ in range(args.frames):
        s.run(None, {name: x})
    dt = time.perf_counter() - t
    print(json.dumps({"frames": args.frames, "threads": args.threads, "seconds": dt, "frames_per_s": args.frames / dt}))


def decoded(path, topic):
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for _, _, message, msg in reader.iter_decoded_messages(topics=[topic]):
            yield message.log_time, msg


def agree(args):
    s = session(args.model, args.threads)
    name = s.get_inputs()[0].name
    maps = {t: np.frombuffer(m.data, dtype=np.uint8) for t, m in decoded(args.labelled, "/harl/semantic")}
    same = total = frames = 0
    for t, msg in decoded(args.input, "/camera/image"):
        if t not in maps:
            continue
        logits = s.run(None, {name: preprocess(msg)})[0][0]
        ours = logits.argmax(axis=0).astype(np.uint8).ravel()
        same += int((ours == maps[t]).sum())
        total += ours.size
        frames += 1
    if frames == 0:
        sys.exit("agree: no frame of IN has a /harl/semantic map in LABELLED")
    share = same / total
    print(json.dumps({"frames": frames, "pixels": total, "agreement": share}))
    if share < args.min:
        sys.exit(f"agree: only {share:.5f} of pixels agree (at least {args.min} expected)")


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("bench")
    b.add_argument("model")
    b.add_argument("--threads", type=int, default=os.cpu_count())
    b.add_argument("--frames", type=int, default=30)
    a = sub.add_parser("agree")
    a.add_argument("model")
    a.add_argument("input")
    a.add_argument("labelled")
    a.add_argument("--threads", type=int, default=os.cpu_count())
    a.add_argument("--min", type=float, default=0.999)
    args = p.parse_args()
    bench(args) if args.cmd == "bench" else agree(args)


if __name__ == "__main__":
    main()
