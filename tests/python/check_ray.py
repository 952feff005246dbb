#!/usr/bin/env python3
"""CI check of deploy/ray/driver.py on a real local Ray cluster (loopback).

    python3 tests/python/check_ray.py HARL_BINARY

Writes 8 logs (`harl synth`) into an S3 bucket (moto_server on loopback) with a manifest
naming their prefix, runs the driver over them in 4 shards with PREFIX in the bucket,
and while a shard's harl is labelling, kills (SIGKILL) the Ray worker running it.
Checks that the driver ends 0, that Ray ran the lost shard again, that every recording
was labelled exactly once over all attempts (the JSON lines of every harl batch run)
with its output in the bucket and no upload left pending, and that `harl batch report`
over the bucket counts all 8. Exit 0, or 1 naming what is wrong. Needs harl built with
the `cloud` feature.
"""

import glob
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from collections import Counter

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from moto_s3 import MotoS3  # noqa: E402

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


def parent_of(pid):
    with open(f"/proc/{pid}/stat") as f:
        return int(f.read().rsplit(")", 1)[1].split()[1])


def harl_batches(manifest):
    out = []
    for d in os.listdir("/proc"):
        if not d.isdigit():
            continue
        try:
            with open(f"/proc/{d}/cmdline", "rb") as f:
                args = f.read().split(b"\0")
        except OSError:
            continue
        if len(args) > 3 and args[1] == b"batch" and manifest.encode() in args and b"report" not in args:
            out.append((int(d), [a.decode() for a in args if a]))
    return out


def main():
    harl = os.path.abspath(sys.argv[1])
    fails = []
    with tempfile.TemporaryDirectory() as tmp, MotoS3() as s3:
        names = []
        for i in range(8):
            p = os.path.join(tmp, f"log{i}.mcap")
            subprocess.run([harl, "synth", "-o", p, "--frames", "12000", "--seed", str(i)], check=True,
                           stderr=subprocess.DEVNULL)
            s3.put(p, f"rec/log{i}.mcap")
            names.append(f"log{i}.mcap")
        with open(os.path.join(tmp, "manifest.txt"), "w") as f:
            f.write(s3.url("rec/") + "\n")
        s3.put(os.path.join(tmp, "manifest.txt"), "manifest.txt")
        manifest = s3.url("manifest.txt")
        out = s3.url("labelled")
        attempts_dir = os.path.join(tmp, "attempts")
        driver = subprocess.Popen([sys.executable, os.path.join(ROOT, "deploy", "ray", "driver.py"), "--manifest",
                                   manifest, "--out", out, "--shards", "4", "--harl", harl, "--attempts", attempts_dir,
                                   "--", "--threads", "1"],
                                  stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=s3.env)
        killed = None
        t0 = time.time()
        while killed is None and time.time() - t0 < 120 and driver.poll() is None:
            for pid, args in harl_batches(manifest):
                # Kill the worker once its shard has labelled something and is on its next item.
                index = args[args.index("--shard-index") + 1]
                lines = glob.glob(os.path.join(attempts_dir, f"shard-{index}-of-4.*.jsonl"))
                if lines and any('"status":"done"' in open(x).read() for x in lines):
                    worker = parent_of(pid)
                    os.kill(worker, signal.SIGKILL)
                    killed = (int(index), worker)
                    break
            time.sleep(0.05)
        stdout, stderr = driver.communicate(timeout=600)
        if killed is None:
            fails.append("no shard was caught mid-run to kill its worker")
        if driver.returncode != 0:
            fails.append(f"driver exit {driver.returncode}: {stderr[-1500:]}")
        results = [json.loads(x) for x in stdout.splitlines() if x.startswith("{")]
        if sorted(r["shard"] for r in results) != [0, 1, 2, 3] or any(r["exit"] != 0 for r in results):
            fails.append(f"shard results: {results}")
        done = Counter()
        attempts = Counter()
        for path in glob.glob(os.path.join(attempts_dir, "*.jsonl")):
            attempts[os.path.basename(path).split(".")[0]] += 1
            for x in open(path):
                item = json.loads(x)
                if item["status"] == "done":
                    done[os.path.basename(item["input"])] += 1
        if killed and attempts[f"shard-{killed[0]}-of-4"] < 2:
            fails.append(f"the killed shard {killed[0]} ran {attempts[f'shard-{killed[0]}-of-4']} times")
        if sorted(done) != sorted(names) or set(done.values()) != {1}:
            fails.append(f"labelled per recording over all attempts: {dict(done)}")
        outputs = s3.keys("labelled/")
        want = sorted([f"labelled/_reports/shard-{i}-of-4.json" for i in range(4)]
                      + [f"labelled/{n.replace('.mcap', '.labelled.mcap')}" for n in names])
        if outputs != want:
            fails.append(f"outputs {outputs}")
        if s3.pending_uploads():
            said = {os.path.basename(p): open(p).read()[-300:] for p in glob.glob(os.path.join(attempts_dir, "*.stderr"))}
            fails.append(f"pending uploads {s3.pending_uploads()}; harl said {said}")
        report = subprocess.run([harl, "batch", "report", out], capture_output=True, text=True, env=s3.env).stdout
        if "4 shard reports of 4" not in report or "failed 0" not in report:
            fails.append(f"batch report: {report}")
        print(f"check_ray: 8 recordings in an S3 bucket in 4 shards; killed the worker of shard {killed and killed[0]}; "
              f"attempts {dict(attempts)}; {report.splitlines()[1] if report else ''}")
    for f in fails:
        print("FAIL", f)
    sys.exit(1 if fails else 0)


if __name__ == "__main__":
    main()
