#!/usr/bin/env python3
"""CI check of harl's object storage against a real S3 protocol server (moto_server on
loopback, path-style, plain HTTP).

    python3 tests/python/check_s3.py HARL_BINARY   (harl built with --features cloud)

1. A simulated log of about 12 MB (larger than harl's 5 MiB multipart part) labelled
   s3 -> s3, s3 -> local and local -> s3: every output holds the same messages as the
   same log labelled on local disk (Python mcap reader), the uploads were multipart
   (moto's request log shows parts 1..3), and nothing is left pending.
2. A log corrupted past its first part: exit 3, the upload that had begun is aborted
   (parts were sent, then the upload deleted): no object, no pending upload.
3. A missing object: exit 3, one line naming it; nothing written.
4. A refused connection and a store that only ever throttles (503 SlowDown): exit 75
   after the store's retries, one line each.
5. A store that throttles the first requests, then answers: the retries carry the run
   through (exit 0).
6. `harl batch` with the manifest, the inputs (a prefix) and PREFIX in the bucket, in 2
   shards: every log labelled once, a rerun skips all of them (ranged reads of the
   outputs' metadata), `harl batch report` over the bucket; SIGTERM while an output is
   uploading: exit 75, no object, no pending upload, and the rerun finishes the rest.
Exit 0, or 1 naming what is wrong.
"""

import http.client
import http.server
import os
import re
import signal
import subprocess
import sys
import tempfile
import threading
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from moto_s3 import MotoS3, free_port  # noqa: E402

from mcap.reader import make_reader  # noqa: E402

FAILS = []


def check(ok, what):
    if not ok:
        FAILS.append(what)
    return ok


def messages(path):
    with open(path, "rb") as f:
        return [(c.topic, m.log_time, bytes(m.data)) for _, c, m in make_reader(f).iter_messages()]


def run(harl, args, env, **kw):
    return subprocess.run([harl, *args], env=env, capture_output=True, text=True, **kw)


def error_line(r):
    lines = [x for x in r.stderr.splitlines() if x.strip()]
    return lines[-1] if lines else ""


class Throttle(http.server.BaseHTTPRequestHandler):
    """503 SlowDown for the first `budget` requests (all, when None), then a proxy to
    `upstream`."""

    budget = None
    upstream = None
    seen = 0

    def log_message(self, *a):
        pass

    def _any(self):
        cls = type(self)
        cls.seen += 1
        body = self.rfile.read(int(self.headers.get("Content-Length") or 0))
        if cls.budget is None or cls.seen <= cls.budget:
            text = b"<Error><Code>SlowDown</Code><Message>Please reduce your request rate.</Message></Error>"
            self.send_response(503)
            self.send_header("Content-Type", "application/xml")
            self.send_header("Content-Length", str(len(text)))
            self.end_headers()
            self.wfile.write(text)
            return
        conn = http.client.HTTPConnection(*cls.upstream)
        conn.request(self.command, self.path, body=body, headers=dict(self.headers))
        r = conn.getresponse()
        data = r.read()
        self.send_response(r.status)
        for k, v in r.getheaders():
            if k.lower() not in ("content-length", "transfer-encoding", "connection", "server", "date"):
                self.send_header(k, v)
        self.send_header("Content-Length", str(len(data)))
        self.end_headers()
        self.wfile.write(data)

    do_GET = do_PUT = do_POST = do_HEAD = do_DELETE = _any


def serve(handler):
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    return srv


def parts_of(s3, key, since):
    pat = re.compile(r'"PUT /%s/%s\?[^"]*partNumber=(\d+)' % (s3.bucket, re.escape(key)))
    return sorted({int(m.group(1)) for line in s3.requests()[since:] for m in [pat.search(line)] if m})


def main():
    harl = os.path.abspath(sys.argv[1])
    with tempfile.TemporaryDirectory() as tmp, MotoS3() as s3:
        env = dict(s3.env, HARL_STORE_RETRIES="3", HARL_STORE_RETRY_TIMEOUT_S="20")
        big = os.path.join(tmp, "big.mcap")
        subprocess.run([harl, "simulate", "-o", big, "--episodes", "6", "--seed", "11", "--traffic", "high",
                        "--occlusion", "full", "--policy", "mixed"], check=True, stderr=subprocess.DEVNULL)
        size = os.path.getsize(big)
        check(size > 2 * 5 * 2**20, f"the big log is {size} bytes, expected over two parts")
        s3.put(big, "in/big.mcap")
        local = os.path.join(tmp, "big.labelled.mcap")
        check(run(harl, ["label", big, "-o", local, "--quiet"], env).returncode == 0, "local label")
        want = messages(local)

        # 1. Both directions and bucket to bucket.
        for src, dst, key in [(s3.url("in/big.mcap"), s3.url("out/a.labelled.mcap"), "out/a.labelled.mcap"),
                              (s3.url("in/big.mcap"), os.path.join(tmp, "b.labelled.mcap"), None),
                              (big, s3.url("out/c.labelled.mcap"), "out/c.labelled.mcap")]:
            since = len(s3.requests())
            r = run(harl, ["label", src, "-o", dst, "--quiet"], env)
            if not check(r.returncode == 0, f"label {src} -> {dst}: exit {r.returncode}: {r.stderr[-800:]}"):
                continue
            got = dst
            if key:
                got = os.path.join(tmp, "got.mcap")
                s3.get(key, got)
                parts = parts_of(s3, key, since)
                check(len(parts) >= 2 and parts == list(range(1, len(parts) + 1)),
                      f"{dst}: expected a multipart upload of 2 or more parts, moto saw parts {parts}")
            check(messages(got) == want, f"{dst}: messages differ from the same log labelled on disk")
        check(not s3.pending_uploads(), f"pending uploads after the good runs: {s3.pending_uploads()}")

        # 2. Corrupt past the first part: exit 3, the begun upload aborted.
        data = bytearray(open(big, "rb").read())
        at = int(len(data) * 0.8)
        data[at:at + 64] = bytes(64)
        bad = os.path.join(tmp, "bad.mcap")
        open(bad, "wb").write(bytes(data))
        s3.put(bad, "in/bad.mcap")
        since = len(s3.requests())
        r = run(harl, ["label", s3.url("in/bad.mcap"), "-o", s3.url("out/bad.labelled.mcap"), "--quiet"], env)
        check(r.returncode == 3, f"corrupt log: exit {r.returncode}: {r.stderr[-500:]}")
        check("bad.mcap" in error_line(r), f"corrupt log: {error_line(r)}")
        sent = parts_of(s3, "out/bad.labelled.mcap", since)
        aborted = any(re.search(r'"DELETE /%s/out/bad.labelled.mcap\?uploadId=' % s3.bucket, x)
                      for x in s3.requests()[since:])
        check(sent and aborted, f"corrupt log: expected parts sent, then the upload aborted; parts {sent}, "
                                f"abort {aborted}")
        check("out/bad.labelled.mcap" not in s3.keys("out/"), "corrupt log: an object was left")
        check(not s3.pending_uploads(), f"corrupt log: pending uploads {s3.pending_uploads()}")

        # 3. A missing object.
        r = run(harl, ["label", s3.url("in/none.mcap"), "-o", s3.url("out/none.labelled.mcap")], env)
        check(r.returncode == 3 and "s3://harl/in/none.mcap" in error_line(r) and len(r.stderr.splitlines()) == 1,
              f"missing object: exit {r.returncode}: {r.stderr}")
        check(not [k for k in s3.keys("out/") if "none" in k], "missing object: something was written")

        # 4. Refused and throttled: exit 75 after the retries.
        refused = dict(env, AWS_ENDPOINT_URL=f"http://127.0.0.1:{free_port()}", HARL_STORE_RETRY_TIMEOUT_S="5")
        r = run(harl, ["label", s3.url("in/big.mcap"), "-o", os.path.join(tmp, "x.mcap")], refused, timeout=120)
        check(r.returncode == 75 and "unavailable" in error_line(r) and len(r.stderr.splitlines()) == 1,
              f"refused: exit {r.returncode}: {r.stderr}")
        Throttle.budget, Throttle.seen = None, 0
        srv = serve(Throttle)
        slow = dict(env, AWS_ENDPOINT_URL=f"http://127.0.0.1:{srv.server_port}", HARL_STORE_RETRY_TIMEOUT_S="5")
        r = run(harl, ["label", big, "-o", s3.url("out/t.labelled.mcap")], slow, timeout=120)
        check(r.returncode == 75 and "unavailable" in error_line(r),
              f"throttled: exit {r.returncode}: {r.stderr}")
        check(Throttle.seen >= 2, f"throttled: the store was asked {Throttle.seen} times, expected retries")

        # 5. Throttled at first, then answering.
        Throttle.budget, Throttle.seen, Throttle.upstream = 2, 0, ("127.0.0.1", s3.port)
        r = run(harl, ["label", s3.url("in/big.mcap"), "-o", s3.url("out/t.labelled.mcap"), "--quiet"], slow,
                timeout=300)
        check(r.returncode == 0, f"throttled, then answering: exit {r.returncode}: {r.stderr[-500:]}")
        srv.shutdown()

        # 6. Batch in the bucket.
        for i in range(4):
            p = os.path.join(tmp, f"run{i}.mcap")
            subprocess.run([harl, "simulate", "-o", p, "--episodes", "1", "--seed", str(100 + i)], check=True,
                           stderr=subprocess.DEVNULL)
            s3.put(p, f"fleet/day1/run{i}.mcap")
        open(os.path.join(tmp, "m.txt"), "w").write("# the day's recordings\ns3://harl/fleet/day1/\n")
        s3.put(os.path.join(tmp, "m.txt"), "manifest.txt")
        prefix = s3.url("batch")
        statuses = []
        for shard in (0, 1):
            r = run(harl, ["batch", "--manifest", s3.url("manifest.txt"), "--out", prefix, "--shard-index",
                           str(shard), "--shard-count", "2", "--threads", "1"], env)
            check(r.returncode == 0, f"batch shard {shard}: exit {r.returncode}: {r.stderr}")
            statuses += re.findall(r'"status":"(\w+)"', r.stdout)
        check(statuses == ["done"] * 4, f"batch: statuses {statuses}")
        want_keys = [f"batch/_reports/shard-{i}-of-2.json" for i in (0, 1)] + \
                    [f"batch/run{i}.labelled.mcap" for i in range(4)]
        check(s3.keys("batch/") == sorted(want_keys), f"batch: keys {s3.keys('batch/')}")
        r = run(harl, ["batch", "--manifest", s3.url("manifest.txt"), "--out", prefix, "--shard-index", "0",
                       "--shard-count", "2", "--threads", "1"], env)
        check(r.returncode == 0 and re.findall(r'"status":"(\w+)"', r.stdout) == ["skipped"] * 2,
              f"batch rerun: {r.stdout} {r.stderr}")
        r = run(harl, ["batch", "report", prefix], env)
        check(r.returncode == 0 and "2 shard reports of 2" in r.stdout and "done 2, skipped 2" in r.stdout,
              f"batch report: {r.stdout} {r.stderr}")

        # SIGTERM while an upload is under way.
        s3.put(big, "fleet/day2/big.mcap")
        open(os.path.join(tmp, "m2.txt"), "w").write("s3://harl/fleet/day2/big.mcap\n")
        since = len(s3.requests())
        p = subprocess.Popen([harl, "batch", "--manifest", os.path.join(tmp, "m2.txt"), "--out", prefix,
                              "--threads", "1"], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        t0 = time.time()
        while not parts_of(s3, "batch/big.labelled.mcap", since) and time.time() - t0 < 120 and p.poll() is None:
            time.sleep(0.05)
        check(p.poll() is None, "SIGTERM: the batch ended before a part was uploaded")
        p.send_signal(signal.SIGTERM)
        _, err = p.communicate(timeout=60)
        check(p.returncode == 75, f"SIGTERM: exit {p.returncode}: {err}")
        check("batch/big.labelled.mcap" not in s3.keys("batch/"), "SIGTERM: an object was left")
        check(not s3.pending_uploads(), f"SIGTERM: pending uploads {s3.pending_uploads()}")
        r = run(harl, ["batch", "--manifest", os.path.join(tmp, "m2.txt"), "--out", prefix, "--threads", "1"], env)
        check(r.returncode == 0 and '"status":"done"' in r.stdout, f"SIGTERM rerun: {r.stdout} {r.stderr}")
        print(f"check_s3: {size / 1e6:.1f} MB log through moto (multipart, aborted, missing, refused, throttled), "
              f"batch of 4 in 2 shards and a SIGTERM mid-upload; {len(s3.requests())} requests")
    for f in FAILS:
        print("FAIL", f)
    sys.exit(1 if FAILS else 0)


if __name__ == "__main__":
    main()
