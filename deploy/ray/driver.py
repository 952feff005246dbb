#!/usr/bin/env python3
"""Fans `harl batch`'s shards out as Ray tasks.

    python3 deploy/ray/driver.py --manifest MANIFEST --out PREFIX --shards N
        [--harl harl] [--address ADDRESS] [--retries 3] [--attempts DIR]
        [-- EXTRA HARL FLAGS]

Each task runs `harl batch --manifest MANIFEST --out PREFIX --shard-index I
--shard-count N` on some worker (each needs the harl binary, and the paths or the
bucket: MANIFEST and PREFIX may be s3://, gs:// or az:// URLs, with the store's
credentials in the workers' environment, e.g. `ray start` run with AWS_* set). harl's
contract does the rest (README "Batch runs"): a shard is idempotent, so Ray may run it
again after exit 75 (stopped, transient) or after losing the worker, and the rerun
redoes nothing done; exit 3 (bad recordings, listed in the shard's report) is final and
reported; exit 2 (configuration) fails the run. harl is started with a parent-death
signal, so a worker that dies takes its harl down cleanly (SIGTERM: nothing left in
flight). Each attempt's JSON lines and messages are kept in --attempts (default PREFIX/_attempts/ for
a local PREFIX, ./harl-attempts/ for a bucket). Prints one JSON line
per shard, then `harl batch report PREFIX`; exits 0 when every shard ended 0, 3 when
some ended 3, 2 on a configuration error, 1 when a shard ran out of retries.

--address: a running cluster (`auto`, or ray://HOST:PORT); without it, a local cluster
on loopback is started for the run.
"""

import argparse
import ctypes
import json
import os
import signal
import subprocess
import sys

import ray


def is_url(spec):
    scheme, sep, _ = spec.partition("://")
    return bool(sep) and scheme != "file" and "/" not in scheme


class Transient(Exception):
    """harl batch exited 75: run the shard again."""


def _die_with_parent():
    # PR_SET_PDEATHSIG: SIGTERM to harl when the Ray worker that started it dies.
    ctypes.CDLL("libc.so.6", use_errno=True).prctl(1, signal.SIGTERM)


@ray.remote
def shard(harl, manifest, out, index, count, extra, attempts):
    os.makedirs(attempts, exist_ok=True)
    log = os.path.join(attempts, f"shard-{index}-of-{count}.{os.getpid()}.jsonl")
    with open(log, "w") as lines, open(log[:-len(".jsonl")] + ".stderr", "w+") as errors:
        run = subprocess.run([harl, "batch", "--manifest", manifest, "--out", out, "--shard-index", str(index),
                              "--shard-count", str(count), *extra],
                             stdout=lines, stderr=errors, preexec_fn=_die_with_parent)
        errors.seek(0)
        error = errors.read().strip()
    if run.returncode == 75:
        raise Transient(error)
    return {"shard": index, "exit": run.returncode, "error": error, "worker_pid": os.getpid()}


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--manifest", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--shards", type=int, required=True)
    ap.add_argument("--harl", default="harl")
    ap.add_argument("--address")
    ap.add_argument("--retries", type=int, default=3)
    ap.add_argument("--attempts", help="where each attempt's JSON lines go")
    ap.add_argument("extra", nargs="*", help="flags passed on to harl batch (after --)")
    a = ap.parse_args()
    manifest, out = (x if is_url(x) else os.path.abspath(x) for x in (a.manifest, a.out))
    attempts = os.path.abspath(a.attempts or ("harl-attempts" if is_url(out) else os.path.join(out, "_attempts")))
    harl = os.path.abspath(a.harl) if os.path.sep in a.harl else a.harl
    if a.address:
        ray.init(address=a.address, log_to_driver=False)
    else:
        ray.init(include_dashboard=False, log_to_driver=False)
    # The store's settings and credentials go with the tasks (runtime_env), so workers on
    # other nodes reach the same bucket.
    forwarded = {k: v for k, v in os.environ.items() if k.startswith(("AWS_", "GOOGLE_", "AZURE_", "HARL_"))}
    task = shard.options(max_retries=a.retries, retry_exceptions=[Transient],
                         runtime_env={"env_vars": forwarded} if forwarded else None)
    pending = [task.remote(harl, manifest, out, i, a.shards, a.extra, attempts) for i in range(a.shards)]
    codes = []
    for i, ref in enumerate(pending):
        try:
            r = ray.get(ref)
        except Exception as e:  # out of retries: lost workers or repeated 75s
            r = {"shard": i, "exit": 1, "error": f"gave up after {a.retries} retries: {type(e).__name__}: {e}"}
        print(json.dumps(r), flush=True)
        codes.append(r["exit"])
    ray.shutdown()
    subprocess.run([harl, "batch", "report", out])
    if 2 in codes:
        sys.exit(2)
    if any(c not in (0, 3) for c in codes):
        sys.exit(1)
    sys.exit(3 if 3 in codes else 0)


if __name__ == "__main__":
    main()
