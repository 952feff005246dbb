#!/usr/bin/env python3
"""IQL training speed: `harl-train fit --algo iql` against d3rlpy's IQL, one run, same
features, same batch size.

harl-train fits first (which also fills its feature cache); this script then reads the
cache entries of the same logs, encoder and attention setting (frames.f32 and
transitions.bin, laid out as crates/harl-train/src/cache.rs documents), hands the rows
to d3rlpy as an MDPDataset and times d3rlpy's IQL (its defaults: 2x256 MLPs, expectile
0.7, temperature 3.0, Adam 3e-4) for the same number of steps, with torch on 2 threads
and on 1. Set-up (dataset building, network creation) is outside both timings. It also
prints the roofline both sides share: torch's (MKL or OpenBLAS) float32 matrix product
on 2 threads at the MLP's shapes and at 1024^3, in GFLOP/s.

    python3 tools/iql_speed.py --harl-train target/release/harl-train \
        --encoder ENC_DIR --data LOG... [--steps 2000] [--batch-size 256]

Needs d3rlpy (PyPI) and numpy.
"""

import argparse
import hashlib
import json
import os
import subprocess
import sys
import tempfile
import time

import numpy as np


def sha256(path):
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


RECORD = np.dtype([("obs", "<u4"), ("next", "<u4"), ("action", "<f4"), ("reward", "<f4"), ("word", "<u4")])


def load_entries(cache, logs, encoder):
    want = {sha256(p) for p in logs}
    enc = sha256(os.path.join(encoder, "encoder.safetensors"))
    obs, act, rew, term, tout = [], [], [], [], []
    found = set()
    for key in sorted(os.listdir(cache)):
        meta_path = os.path.join(cache, key, "meta.json")
        if not os.path.exists(meta_path):
            continue
        meta = json.load(open(meta_path))
        if meta["log_sha256"] not in want or meta["encoder_sha256"] != enc or not meta["attention"]:
            continue
        found.add(meta["log_sha256"])
        d = meta["feature_dim"]
        frames = np.fromfile(os.path.join(cache, key, "frames.f32"), dtype="<f4").reshape(-1, d)
        tr = np.fromfile(os.path.join(cache, key, "transitions.bin"), dtype=RECORD)
        episode = tr["word"] & 0x7FFFFFFF
        terminal = (tr["word"] >> 31) == 1
        last = np.append(episode[1:] != episode[:-1], True)
        obs.append(frames[tr["obs"]])
        act.append(tr["action"][:, None])
        rew.append(tr["reward"])
        term.append(terminal.astype(np.float32))
        tout.append((last & ~terminal).astype(np.float32))
    if found != want:
        sys.exit(f"iql_speed: cache {cache}: expected entries for {len(want)} logs, found {len(found)}")
    return (np.concatenate(obs), np.concatenate(act), np.concatenate(rew),
            np.concatenate(term), np.concatenate(tout))


def d3rlpy_steps_per_s(arrays, steps, batch_size, threads):
    import d3rlpy
    import torch

    torch.set_num_threads(threads)
    o, a, r, t, to = arrays
    o = (o - o.mean(0)) / np.maximum(o.std(0), 1e-3)
    dataset = d3rlpy.dataset.MDPDataset(o.astype(np.float32), a, r, t, timeouts=to)
    iql = d3rlpy.algos.IQLConfig(batch_size=batch_size).create(device="cpu:0")
    iql.build_with_dataset(dataset)
    iql.fit(dataset, n_steps=20, n_steps_per_epoch=20, show_progress=False,
            logger_adapter=d3rlpy.logging.NoopAdapterFactory())
    start = time.perf_counter()
    iql.fit(dataset, n_steps=steps, n_steps_per_epoch=steps, show_progress=False,
            logger_adapter=d3rlpy.logging.NoopAdapterFactory())
    return steps / (time.perf_counter() - start)


def matmul_gflops(m, k, n, threads, seconds=2.0):
    import torch
    torch.set_num_threads(threads)
    a, b = torch.randn(m, k), torch.randn(k, n)
    for _ in range(3):
        a @ b
    runs, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds:
        a @ b
        runs += 1
    return 2.0 * m * k * n * runs / (time.perf_counter() - start) / 1e9


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--harl-train", required=True)
    ap.add_argument("--encoder", required=True)
    ap.add_argument("--data", nargs="+", required=True)
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--batch-size", type=int, default=256)
    args = ap.parse_args()
    cpu = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
    model = next((l.split(":", 1)[1].strip() for l in cpu.splitlines() if l.startswith("Model name")), "?")
    with tempfile.TemporaryDirectory() as tmp:
        cache = os.environ.get("HARL_CACHE_DIR") or os.path.join(tmp, "cache")
        out = os.path.join(tmp, "run")
        subprocess.run([args.harl_train, "fit", "--algo", "iql", "--encoder", args.encoder,
                        "--data", *args.data, "--out", out, "--steps", str(args.steps),
                        "--batch-size", str(args.batch_size), "--cache", cache,
                        "--checkpoint-every", str(args.steps)], check=True)
        summary = json.load(open(os.path.join(out, "summary.json")))
        arrays = load_entries(cache, args.data, args.encoder)
    ours = summary["steps_per_s"]
    result = {"cpu": model, "steps": args.steps, "batch_size": args.batch_size,
              "feature_dim": summary["feature_dim"], "transitions": summary["transitions"],
              "harl_train_steps_per_s": ours}
    for threads in (2, 1):
        result[f"d3rlpy_{threads}_threads_steps_per_s"] = d3rlpy_steps_per_s(arrays, args.steps, args.batch_size, threads)
    result["ratio_vs_d3rlpy_2_threads"] = ours / result["d3rlpy_2_threads_steps_per_s"]
    d, b = summary["feature_dim"], args.batch_size
    result["torch_matmul_gflops_2_threads"] = {
        f"{b}x{d + 1}x256": matmul_gflops(b, d + 1, 256, 2),
        f"{b}x256x256": matmul_gflops(b, 256, 256, 2),
        "1024x1024x1024": matmul_gflops(1024, 1024, 1024, 2),
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
