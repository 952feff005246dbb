#!/usr/bin/env python3
"""Training speed: `harl-train fit --algo A` against d3rlpy's A, one run, same features,
same batch size, for each A of --algos (iql, cql, td3bc).

harl-train fits first (which also fills its feature cache); this script then reads the
cache entries of the same logs, encoder and attention setting (frames.f32 and
transitions.bin, laid out as crates/harl-train/src/cache.rs documents), hands the rows
to d3rlpy as an MDPDataset and times d3rlpy's algorithm with its defaults (2x256 MLPs;
IQL: expectile 0.7, temperature 3.0, Adam 3e-4; CQL: 10 sampled actions, conservative
weight 5, alpha fixed as harl-train's default (alpha_learning_rate 0); TD3+BC: alpha
2.5, actor every second step) for the same number of steps, with torch on 2 threads
and on 1; harl-train a second time with glibc's allocator defaults
(HARL_TRAIN_MALLOC=default). Set-up (dataset building, network creation) is outside
the timings. It also prints the roofline both sides share: torch's (MKL or OpenBLAS)
float32 matrix product on 2 threads at the MLP's shapes and at 1024^3, in GFLOP/s.

    python3 tools/fit_speed.py --harl-train target/release/harl-train \
        --encoder ENC_DIR --data LOG... [--algos iql cql td3bc] [--steps 2000] \
        [--batch-size 256]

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


def load_entries(cache, logs, encoder, dim):
    """The cached rows of `logs` under `encoder` with attention, `dim` floats a row (the
    cache also keeps the entries of other feature settings, such as --risk-features)."""
    want = {sha256(p) for p in logs}
    enc = sha256(os.path.join(encoder, "encoder.safetensors"))
    obs, act, rew, term, tout = [], [], [], [], []
    found = set()
    for key in sorted(os.listdir(cache)):
        meta_path = os.path.join(cache, key, "meta.json")
        if not os.path.exists(meta_path):
            continue
        meta = json.load(open(meta_path))
        if (meta["log_sha256"] not in want or meta["log_sha256"] in found
                or meta["encoder_sha256"] != enc or not meta["attention"] or meta["feature_dim"] != dim):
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
        sys.exit(f"fit_speed: cache {cache}: expected entries for {len(want)} logs, found {len(found)}")
    return (np.concatenate(obs), np.concatenate(act), np.concatenate(rew),
            np.concatenate(term), np.concatenate(tout))


def d3rlpy_config(algo, batch_size):
    import d3rlpy
    if algo == "iql":
        return d3rlpy.algos.IQLConfig(batch_size=batch_size)
    if algo == "cql":
        return d3rlpy.algos.CQLConfig(batch_size=batch_size, alpha_learning_rate=0.0)
    if algo == "td3bc":
        return d3rlpy.algos.TD3PlusBCConfig(batch_size=batch_size)
    sys.exit(f"fit_speed: --algos: expected iql, cql or td3bc, found {algo}")


def d3rlpy_steps_per_s(algo, arrays, steps, batch_size, threads):
    import d3rlpy
    import torch

    torch.set_num_threads(threads)
    o, a, r, t, to = arrays
    o = (o - o.mean(0)) / np.maximum(o.std(0), 1e-3)
    dataset = d3rlpy.dataset.MDPDataset(o.astype(np.float32), a, r, t, timeouts=to)
    learner = d3rlpy_config(algo, batch_size).create(device="cpu:0")
    learner.build_with_dataset(dataset)
    learner.fit(dataset, n_steps=20, n_steps_per_epoch=20, show_progress=False,
                logger_adapter=d3rlpy.logging.NoopAdapterFactory())
    start = time.perf_counter()
    learner.fit(dataset, n_steps=steps, n_steps_per_epoch=steps, show_progress=False,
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
    ap.add_argument("--algos", nargs="+", default=["iql"])
    ap.add_argument("--steps", type=int, default=2000)
    ap.add_argument("--batch-size", type=int, default=256)
    args = ap.parse_args()
    cpu = subprocess.run(["lscpu"], capture_output=True, text=True).stdout
    model = next((l.split(":", 1)[1].strip() for l in cpu.splitlines() if l.startswith("Model name")), "?")
    result = {"cpu": model, "steps": args.steps, "batch_size": args.batch_size}
    with tempfile.TemporaryDirectory() as tmp:
        cache = os.environ.get("HARL_CACHE_DIR") or os.path.join(tmp, "cache")
        for algo in args.algos:
            d3rlpy_config(algo, args.batch_size)
            row = {}
            for malloc in ("tuned", "default"):
                out = os.path.join(tmp, f"{algo}-{malloc}")
                env = dict(os.environ, HARL_TRAIN_MALLOC=malloc)
                subprocess.run([args.harl_train, "fit", "--algo", algo, "--encoder", args.encoder,
                                "--data", *args.data, "--out", out, "--steps", str(args.steps),
                                "--batch-size", str(args.batch_size), "--cache", cache,
                                "--checkpoint-every", str(args.steps)], check=True, env=env)
                summary = json.load(open(os.path.join(out, "summary.json")))
                key = "harl_train_steps_per_s" if malloc == "tuned" else "harl_train_glibc_defaults_steps_per_s"
                row[key] = summary["steps_per_s"]
            arrays = load_entries(cache, args.data, args.encoder, summary["feature_dim"])
            ours = row["harl_train_steps_per_s"]
            for threads in (2, 1):
                row[f"d3rlpy_{threads}_threads_steps_per_s"] = d3rlpy_steps_per_s(
                    algo, arrays, args.steps, args.batch_size, threads)
            row["ratio_vs_d3rlpy_2_threads"] = ours / row["d3rlpy_2_threads_steps_per_s"]
            result[algo] = row
            result["feature_dim"] = summary["feature_dim"]
            result["transitions"] = summary["transitions"]
    d, b = result["feature_dim"], args.batch_size
    result["torch_matmul_gflops_2_threads"] = {
        f"{b}x{d + 1}x256": matmul_gflops(b, d + 1, 256, 2),
        f"{b}x256x256": matmul_gflops(b, 256, 256, 2),
        "1024x1024x1024": matmul_gflops(1024, 1024, 1024, 2),
    }
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
