#!/usr/bin/env python3
"""onnxruntime beside harl: bare inference speed, and argmax agreement with harl's maps.

    python3 tools/ort_peer.py bench MODEL.onnx [--threads N] [--frames N] [--sessions K]
        one onnxruntime session with N intra-op threads, batch 1, on a fixed input
        (--sessions K: K sessions of N / K threads side by side); prints
        {"frames_per_s": ...} as JSON.
    python3 tools/ort_peer.py agree MODEL.onnx IN.mcap LABELLED.mcap [--min 0.999]
        preprocesses IN's camera frames as harl documents (BT.601 luma rounded to 8 bits,
        bilinear resize with half-pixel centres, x / 255, (x - 0.449) / 0.226), runs
        onnxruntime, and compares the per-pixel argmax with the /harl/semantic maps harl
        wrote (`harl label --model MODEL --prefer-model --write-semantic`). Exits 1 when
        less than --min of the pixels agree.
    OPENBLAS_NUM_THREADS=N python3 tools/ort_peer.py cost MODEL.onnx
        the model's parameters and multiply-adds a frame (Conv nodes, from ONNX shape
        inference), and the best float32 matrix product numpy (OpenBLAS) reaches on this
        machine with N threads: a practical ceiling on what any CPU runtime can do.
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
    """--sessions K: K Python threads, each with its own session of threads / K
    intra-op threads (onnxruntime releases the GIL while it runs)."""
    import threading

    k = max(1, args.sessions)
    sessions = [session(args.model, max(1, args.threads // k)) for _ in range(k)]
    x = np.random.default_rng(0).normal(size=(1, 1, SIZE, SIZE)).astype(np.float32)
    name = sessions[0].get_inputs()[0].name
    for s in sessions:
        for _ in range(2):
            s.run(None, {name: x})
    shares = [args.frames // k + (i < args.frames % k) for i in range(k)]
    workers = [threading.Thread(target=lambda s=s, n=n: [s.run(None, {name: x}) for _ in range(n)])
               for s, n in zip(sessions, shares)]
    t = time.perf_counter()
    for w in workers:
        w.start()
    for w in workers:
        w.join()
    dt = time.perf_counter() - t
    print(json.dumps({"frames": args.frames, "threads": args.threads, "sessions": k,
                      "seconds": dt, "frames_per_s": args.frames / dt}))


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


def cost(args):
    import onnx
    from onnx import numpy_helper, shape_inference

    model = shape_inference.infer_shapes(onnx.load(args.model))
    g = model.graph
    init = {t.name: numpy_helper.to_array(t) for t in g.initializer}
    shapes = {}
    for v in list(g.value_info) + list(g.output) + list(g.input):
        shapes[v.name] = [d.dim_value or 1 for d in v.type.tensor_type.shape.dim]  # batch 1
    macs = 0
    for n in g.node:
        if n.op_type != "Conv":
            continue
        w = init[n.input[1]]  # [out, in / groups, kh, kw]
        out = shapes[n.output[0]]
        macs += int(np.prod(out[1:])) * int(np.prod(w.shape[1:]))
    params = sum(int(v.size) for v in init.values())
    n = 2048
    rng = np.random.default_rng(0)
    a = rng.standard_normal((n, n), dtype=np.float32)
    b = rng.standard_normal((n, n), dtype=np.float32)
    a @ b
    best = float("inf")
    for _ in range(5):
        t = time.perf_counter()
        a @ b
        best = min(best, time.perf_counter() - t)
    gemm = 2 * n**3 / best / 1e9
    print(json.dumps({"parameters": params, "gmacs_per_frame": macs / 1e9,
                      "gflop_per_frame": 2 * macs / 1e9, "gemm_gflop_per_s": gemm,
                      "frames_per_s_at_gemm_speed": gemm / (2 * macs / 1e9)}))


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="cmd", required=True)
    b = sub.add_parser("bench")
    b.add_argument("model")
    b.add_argument("--threads", type=int, default=os.cpu_count())
    b.add_argument("--frames", type=int, default=30)
    b.add_argument("--sessions", type=int, default=1)
    a = sub.add_parser("agree")
    a.add_argument("model")
    a.add_argument("input")
    a.add_argument("labelled")
    a.add_argument("--threads", type=int, default=os.cpu_count())
    a.add_argument("--min", type=float, default=0.999)
    c = sub.add_parser("cost")
    c.add_argument("model")
    args = p.parse_args()
    {"bench": bench, "agree": agree, "cost": cost}[args.cmd](args)


if __name__ == "__main__":
    main()
