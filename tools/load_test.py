#!/usr/bin/env python3
"""Load test of `harl serve` on loopback, bounded in requests and time.

    python3 tools/load_test.py [--harl target/release/harl] [--dir target/loadtest]
        [--sizes 1000 10000 50000] [--clients 8 64] [--requests 48] [--concurrent N]
        [--queue Q]

For each log size (frames per log, logs made by `harl synth`), a fresh
server (`harl serve --listen 127.0.0.1:0 --max-concurrent N --queue Q`, Q = N unless
given) takes REQUESTS uploads from
each number of CLIENTS threads: valid logs, malformed bodies (random bytes) and truncated
logs (the first half of a valid one) mixed in, every body sent in 64 KiB pieces with
chunked transfer encoding (256 KiB chunks) after `Expect: 100-continue` (as curl sends
large bodies: a refused request costs no upload). A 503 (which must carry Retry-After)
is retried with backoff from 20 ms doubling to 250 ms, jittered (the header's 1 s
would leave the server idle while requests wait).
Printed per run:
- throughput (frames of valid requests over the run's wall time) against `harl label`
  of the same valid logs from disk, N processes at a time, on the same machine;
- p50 / p99 request latency; for valid requests, the time to the answer's first byte and
  whether it came before the upload's last byte; 503s seen;
- the server's peak resident memory (VmHWM) per run, to compare as the logs grow;
- the CPU time the load generator itself used (it shares the machine with the server);
- checks: every valid answer's label messages equal the ones `harl label` writes for the
  log (read with the public Python mcap reader); every malformed or truncated body got
  422 (or, if the answer had begun, a body cut before the MCAP footer).
Exit 0 when every check holds, 1 otherwise. Stops by itself (each request has a timeout).
"""

import argparse
import io
import json
import os
import random
import re
import socket
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor

from mcap.reader import make_reader

PIECE = 64 << 10
UPLOAD_PIECE = 256 << 10


def labels_of(data):
    """(log_time, bytes) of every /harl/reward message, in log-time order."""
    reader = make_reader(io.BytesIO(data))
    return [(m.log_time, bytes(m.data)) for _, _, m in
            reader.iter_messages(topics=["/harl/reward"], log_time_order=True)]


def has_footer(data):
    return len(data) >= 8 and data[-8:] == b"\x89MCAP0\r\n"


class Server:
    def __init__(self, harl, concurrent, queue=0):
        self.proc = subprocess.Popen(
            [harl, "serve", "--listen", "127.0.0.1:0", "--max-concurrent", str(concurrent),
             "--queue", str(queue), "--idle-timeout-s", "30"],
            stderr=subprocess.PIPE, text=True)
        line = self.proc.stderr.readline()
        m = re.search(r"http://([\d.]+):(\d+)", line)
        if not m:
            raise SystemExit(f"load_test: the server did not start: {line.strip()}")
        self.host, self.port = m.group(1), int(m.group(2))
        threading.Thread(target=self.proc.stderr.read, daemon=True).start()

    def peak_mib(self):
        with open(f"/proc/{self.proc.pid}/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
        return float("nan")

    def stop(self):
        self.proc.terminate()
        try:
            self.proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            self.proc.kill()


RETRY_S = 0.02


def read_head(f):
    """Status and headers (lower-case names) of one HTTP/1.1 response."""
    line = f.readline()
    if not line:
        raise ConnectionError("the server closed the connection")
    status = int(line.split()[1])
    headers = {}
    while True:
        h = f.readline()
        if h in (b"\r\n", b"\n", b""):
            return status, headers
        k, _, v = h.decode("latin-1").partition(":")
        headers[k.strip().lower()] = v.strip()


def read_body(f, headers):
    """The body, and whether it ended properly (chunked: its last chunk)."""
    if "content-length" in headers:
        n = int(headers["content-length"])
        data = f.read(n)
        return data, len(data) == n
    out = []
    while True:
        size = f.readline()
        if not size:
            return b"".join(out), False
        try:
            n = int(size.strip(), 16)
        except ValueError:
            return b"".join(out), False
        if n == 0:
            f.readline()
            return b"".join(out), True
        piece = f.read(n + 2)
        if len(piece) < n + 2:
            return b"".join(out) + piece[:n], False
        out.append(piece[:n])


def post(server, body, timeout=600):
    """One upload, as curl sends large bodies: `Expect: 100-continue`, then the body in
    64 KiB chunks while a second thread reads the answer. Returns status, answer bytes,
    latency, time to the answer's first byte, the upload's end, and the 503s seen."""
    busy = 0
    while True:
        start = time.perf_counter()
        try:
            sock = socket.create_connection((server.host, server.port), timeout=timeout)
        except OSError as e:
            return {"status": -1, "error": str(e), "data": b"", "latency": 0, "ttfb": None,
                    "upload_end": None, "start": start, "busy": busy}
        f = sock.makefile("rb")
        sock.sendall(b"POST /v1/label HTTP/1.1\r\nHost: loopback\r\nContent-Type: application/x-mcap\r\n"
                     b"Transfer-Encoding: chunked\r\nExpect: 100-continue\r\nConnection: close\r\n\r\n")
        try:
            status, headers = read_head(f)
        except (OSError, ValueError, IndexError) as e:
            sock.close()
            return {"status": -1, "error": str(e), "data": b"", "latency": 0, "ttfb": None,
                    "upload_end": None, "start": start, "busy": busy}
        if status == 503:
            read_body(f, headers)
            sock.close()
            busy += 1
            if "retry-after" not in headers:
                return {"status": 503, "error": "503 without Retry-After", "data": b"", "latency": 0,
                        "ttfb": None, "upload_end": None, "start": start, "busy": busy}
            # Back off from 20 ms, doubling up to 250 ms (with jitter), not the header's
            # 1 s: a slot that frees is soon taken, and 64 waiting clients do not flood
            # the server.
            time.sleep(min(0.25, RETRY_S * 2 ** min(busy, 4)) * (0.5 + random.random()))
            continue
        if status != 100:
            data, _ = read_body(f, headers)
            sock.close()
            return {"status": status, "data": data, "latency": time.perf_counter() - start,
                    "ttfb": time.perf_counter() - start, "upload_end": None, "start": start, "busy": busy}
        answer = {}

        def reader():
            try:
                st, hd = read_head(f)
                answer["ttfb"] = time.perf_counter() - start
                data, complete = read_body(f, hd)
                answer.update(status=st, data=data, complete=complete)
            except (OSError, ValueError, IndexError) as e:
                answer.update(status=-1, error=str(e), data=b"")
            answer["latency"] = time.perf_counter() - start

        t = threading.Thread(target=reader, name="answer")
        t.start()
        upload_end = None
        try:
            view = memoryview(body)
            for i in range(0, len(body), UPLOAD_PIECE):
                piece = view[i:i + UPLOAD_PIECE]
                sock.sendmsg([b"%x\r\n" % len(piece), piece, b"\r\n"])
            sock.sendall(b"0\r\n\r\n")
            upload_end = time.perf_counter()
        except OSError:
            pass  # the server answered and stopped reading (a bad log): the answer says why
        t.join(timeout)
        sock.close()
        return {"status": answer.get("status", -1), "data": answer.get("data", b""),
                "error": answer.get("error"), "latency": answer.get("latency", 0),
                "ttfb": answer.get("ttfb"), "upload_end": upload_end, "start": start, "busy": busy}


def percentile(values, p):
    values = sorted(values)
    if not values:
        return float("nan")
    k = min(len(values) - 1, max(0, round(p / 100 * (len(values) - 1))))
    return values[k]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--harl", default="target/release/harl")
    ap.add_argument("--dir", default="target/loadtest")
    ap.add_argument("--sizes", type=int, nargs="+", default=[1000, 10000, 50000])
    ap.add_argument("--clients", type=int, nargs="+", default=[8, 64])
    ap.add_argument("--requests", type=int, default=48)
    ap.add_argument("--concurrent", type=int, default=os.cpu_count() or 2)
    ap.add_argument("--queue", type=int, default=None,
                    help="the server's --queue (default: as many as --concurrent)")
    args = ap.parse_args()
    if args.queue is None:
        args.queue = args.concurrent
    os.makedirs(args.dir, exist_ok=True)
    harl = os.path.abspath(args.harl)
    rng = random.Random(7)
    problems = []
    results = []

    for frames in args.sizes:
        logs = []
        for seed in (1, 2):
            path = os.path.join(args.dir, f"synth-{frames}-{seed}.mcap")
            if not os.path.exists(path):
                subprocess.run([harl, "synth", "-o", path, "--frames", str(frames), "--seed", str(seed)],
                               check=True)
            logs.append(path)
        expected, bodies = {}, {}
        for path in logs:
            out = path.replace(".mcap", ".labelled.mcap")
            subprocess.run([harl, "label", path, "-o", out, "--quiet"], check=True)
            expected[path] = labels_of(open(out, "rb").read())
            bodies[path] = open(path, "rb").read()
        valid = logs
        truncated = bodies[logs[0]][: len(bodies[logs[0]]) // 2]
        malformed = bytes(rng.getrandbits(8) for _ in range(200_000))

        for clients in args.clients:
            jobs = []
            for i in range(args.requests):
                kind = "valid" if i % 6 not in (4, 5) else ("truncated" if i % 6 == 4 else "malformed")
                jobs.append((kind, valid[i % len(valid)]))
            rng.shuffle(jobs)
            server = Server(harl, args.concurrent, args.queue)
            t0 = time.perf_counter()

            def run(job):
                kind, path = job
                body = {"valid": bodies[path], "truncated": truncated, "malformed": malformed}[kind]
                r = post(server, body)
                r["kind"], r["path"] = kind, path
                return r

            cpu0 = os.times()
            with ThreadPoolExecutor(max_workers=clients) as pool:
                answers = list(pool.map(run, jobs))
            wall = time.perf_counter() - t0
            cpu1 = os.times()
            client_cpu = (cpu1.user - cpu0.user) + (cpu1.system - cpu0.system)
            peak = server.peak_mib()
            server.stop()

            ok = [a for a in answers if a["kind"] == "valid"]
            bad = [a for a in answers if a["kind"] != "valid"]
            for a in ok:
                if a["status"] != 200:
                    problems.append(f"{frames} frames, {clients} clients: a valid log got {a['status']}: "
                                    f"{a['data'][:200]!r}")
                elif labels_of(a["data"]) != expected[a["path"]]:
                    problems.append(f"{frames} frames, {clients} clients: labels differ from harl label's")
            for a in bad:
                cut = a["status"] == 200 and not has_footer(a["data"])
                if a["status"] != 422 and not cut:
                    problems.append(f"{frames} frames, {clients} clients: a {a['kind']} body got "
                                    f"{a['status']} ({len(a['data'])} bytes)")
            frames_ok = sum(len(expected[a["path"]]) for a in ok if a["status"] == 200)

            # The same valid logs from disk, N `harl label` processes at a time.
            t1 = time.perf_counter()
            with ThreadPoolExecutor(max_workers=args.concurrent) as pool:
                list(pool.map(lambda j: subprocess.run(
                    [harl, "label", j[1], "-o", j[1] + f".disk{threading.get_ident()}.mcap", "--quiet",
                     "--threads", "1"], check=True), [j for j in jobs if j[0] == "valid"]))
            disk_wall = time.perf_counter() - t1
            for f in os.listdir(args.dir):
                if ".disk" in f:
                    os.remove(os.path.join(args.dir, f))

            ttfb = [a["ttfb"] for a in ok if a["ttfb"] is not None]
            early = sum(1 for a in ok if a["ttfb"] is not None and a["upload_end"] is not None
                        and a["start"] + a["ttfb"] < a["upload_end"])
            row = {
                "frames_per_log": frames,
                "clients": clients,
                "requests": len(answers),
                "valid": len(ok),
                "served_fps": frames_ok / wall,
                "disk_fps": frames_ok / disk_wall,
                "ratio": (frames_ok / wall) / (frames_ok / disk_wall),
                "p50_s": percentile([a["latency"] for a in answers], 50),
                "p99_s": percentile([a["latency"] for a in answers], 99),
                "ttfb_p50_s": percentile(ttfb, 50),
                "first_byte_before_upload_end": early,
                "busy_503": sum(a["busy"] for a in answers),
                "status": dict(sorted({str(s): sum(1 for a in answers if a["status"] == s)
                                       for s in {a["status"] for a in answers}}.items())),
                "server_peak_mib": peak,
                "client_cpu_s": client_cpu,
                "wall_s": wall,
            }
            results.append(row)
            print(json.dumps(row), flush=True)

    for p in problems:
        print(f"load_test: {p}")
    print(f"load_test: {'OK' if not problems else f'{len(problems)} problems'}")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
