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
   after the store's retries, one line each; an output to a bucket that does not exist:
   exit 2 (the store refused), one line.
5. A store that throttles the first requests, then answers: the retries carry the run
   through (exit 0). Conditional writes in `harl batch`: an output written by another
   attempt between the skip check and the write (one PUT, or a multipart upload) is not
   overwritten and the item is reported skipped; an output that is not harl's (or of
   another configuration) is replaced.
6. `harl batch` with the manifest, the inputs (a prefix) and PREFIX in the bucket, in 2
   shards: every log labelled once, each output (under one part) one PUT, a rerun skips all of them (ranged reads of the
   outputs' metadata), `harl batch report` over the bucket; SIGTERM while an output is
   uploading: exit 75, no object, no pending upload, and the rerun finishes the rest.
7. `harl watch` from a prefix to a prefix: each log labelled once into the same folder
   below DST, as on disk; a restarted watcher skips them.
8. `harl import a2d2` from the fixture tree uploaded to the bucket, into the bucket: the
   same messages as imported from disk; a missing prefix: exit 3, one line.
Exit 0, or 1 naming what is wrong.
"""

import http.client
import json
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
    `upstream`, calling `hook(method, path)` (when set) before it forwards a request."""

    budget = None
    upstream = None
    seen = 0
    hook = None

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
        if cls.hook:
            cls.hook(self.command, self.path)
        conn = http.client.HTTPConnection(*cls.upstream)
        conn.request(self.command, self.path, body=body, headers=dict(self.headers))
        r = conn.getresponse()
        data = r.read()
        self.send_response(r.status)
        for k, v in r.getheaders():
            if k.lower() not in ("content-length", "transfer-encoding", "connection", "server", "date"):
                self.send_header(k, v)
        self.send_header("Content-Length", r.getheader("Content-Length", "0") if self.command == "HEAD"
                         else str(len(data)))
        self.end_headers()
        self.wfile.write(data)

    do_GET = do_PUT = do_POST = do_HEAD = do_DELETE = _any


def serve(handler):
    srv = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
    threading.Thread(target=srv.serve_forever, daemon=True).start()
    return srv


def messages_of_label(harl, log, tmp):
    out = os.path.join(tmp, "local-" + os.path.basename(log))
    subprocess.run([harl, "label", log, "-o", out, "--quiet"], check=True)
    return messages(out)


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

        # 4b. No such bucket: the store refused, exit 2, one line.
        r = run(harl, ["label", big, "-o", "s3://no-such-bucket/x.mcap"], env, timeout=120)
        check(r.returncode == 2 and "no-such-bucket" in error_line(r) and len(r.stderr.splitlines()) == 1,
              f"no such bucket: exit {r.returncode}: {r.stderr}")

        # 5. Throttled at first, then answering.
        Throttle.budget, Throttle.seen, Throttle.upstream = 2, 0, ("127.0.0.1", s3.port)
        r = run(harl, ["label", s3.url("in/big.mcap"), "-o", s3.url("out/t.labelled.mcap"), "--quiet"], slow,
                timeout=300)
        check(r.returncode == 0, f"throttled, then answering: exit {r.returncode}: {r.stderr[-500:]}")

        # 5b. Conditional writes in `harl batch` (through the same proxy, now only
        # forwarding): another attempt's output appearing between the skip check and
        # the write, for a one-PUT output and for a multipart one, is not overwritten
        # (the item is reported skipped, nothing is pending); a stale output (another
        # configuration) is replaced.
        small = os.path.join(tmp, "small.mcap")
        subprocess.run([harl, "simulate", "-o", small, "--episodes", "1", "--seed", "7"], check=True,
                       stderr=subprocess.DEVNULL)
        s3.put(small, "race/in/small.mcap")
        s3.put(big, "race/in/big.mcap")
        open(os.path.join(tmp, "race.txt"), "w").write("s3://harl/race/in/\n")
        other = b"written by another attempt"

        def racer(method, path):
            for name in ("small", "big"):
                key = f"race/out/{name}.labelled.mcap"
                if method == "PUT" and path.startswith(f"/{s3.bucket}/{key}") and key not in raced:
                    raced.add(key)
                    s3.client.put_object(Bucket=s3.bucket, Key=key, Body=other)

        raced = set()
        Throttle.budget, Throttle.hook = 0, racer
        r = run(harl, ["batch", "--manifest", os.path.join(tmp, "race.txt"), "--out", s3.url("race/out"),
                       "--threads", "1"], slow, timeout=300)
        Throttle.hook = None
        lines = [json.loads(x) for x in r.stdout.splitlines()]
        check(r.returncode == 0 and sorted(x["status"] for x in lines) == ["skipped", "skipped"]
              and all("another attempt" in x.get("reason", "") for x in lines),
              f"race: exit {r.returncode}, {lines}: {r.stderr[-500:]}")
        for name in ("small", "big"):
            body = s3.client.get_object(Bucket=s3.bucket, Key=f"race/out/{name}.labelled.mcap")["Body"].read()
            check(body == other, f"race: {name}'s output was overwritten ({len(body)} bytes)")
        check(not s3.pending_uploads(), f"race: pending uploads {s3.pending_uploads()}")
        # The outputs now there are not harl's: the next run replaces them (If-Match).
        r = run(harl, ["batch", "--manifest", os.path.join(tmp, "race.txt"), "--out", s3.url("race/out"),
                       "--threads", "1"], slow, timeout=300)
        statuses = re.findall(r'"status":"(\w+)"', r.stdout)
        check(r.returncode == 0 and statuses == ["done", "done"], f"stale outputs: {r.stdout} {r.stderr[-300:]}")
        s3.get("race/out/small.labelled.mcap", os.path.join(tmp, "race-small.mcap"))
        check(messages(os.path.join(tmp, "race-small.mcap")) == messages_of_label(harl, small, tmp),
              "stale outputs: the replaced output differs from the log labelled on disk")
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
        since = len(s3.requests())
        for shard in (0, 1):
            r = run(harl, ["batch", "--manifest", s3.url("manifest.txt"), "--out", prefix, "--shard-index",
                           str(shard), "--shard-count", "2", "--threads", "1"], env)
            check(r.returncode == 0, f"batch shard {shard}: exit {r.returncode}: {r.stderr}")
            statuses += re.findall(r'"status":"(\w+)"', r.stdout)
        check(statuses == ["done"] * 4, f"batch: statuses {statuses}")
        for i in range(4):
            key = re.escape(f"/{s3.bucket}/batch/run{i}.labelled.mcap")
            puts = [x for x in s3.requests()[since:] if re.search(r'"PUT %s[ ?]' % key, x)]
            multipart = [x for x in s3.requests()[since:] if re.search(r'"POST %s\?' % key, x)]
            check(len(puts) == 1 and not multipart,
                  f"batch: run{i}'s output (under one part) expected as one PUT, found {puts + multipart}")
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

        # 7. `harl watch` from a prefix to a prefix, keeping the folders below it.
        for i in range(2):
            s3.put(os.path.join(tmp, f"run{i}.mcap"), f"landing/car{i}/run{i}.mcap")
        watch = [harl, "watch", s3.url("landing/"), s3.url("watched"), "--once", "--interval", "0.3",
                 "--threads", "1"]
        r = run(harl, watch[1:], env)
        got = sorted((x["status"], x.get("output")) for x in map(json.loads, r.stdout.splitlines()))
        want = [("labelled", s3.url(f"watched/car{i}/run{i}.labelled.mcap")) for i in range(2)]
        check(r.returncode == 0 and got == want, f"watch: exit {r.returncode}, {got}: {r.stderr[-500:]}")
        s3.get("watched/car1/run1.labelled.mcap", os.path.join(tmp, "w1.mcap"))
        check(messages(os.path.join(tmp, "w1.mcap")) == messages_of_label(harl, os.path.join(tmp, "run1.mcap"), tmp),
              "watch: the watched output differs from the same log labelled on disk")
        r = run(harl, watch[1:], env)
        check(r.returncode == 0 and re.findall(r'"status":"(\w+)"', r.stdout) == ["skipped"] * 2,
              f"watch restarted: {r.stdout} {r.stderr[-300:]}")
        # 8. `harl import a2d2` from a bucket (the fixture tree uploaded as objects), to
        # the bucket: the same messages as imported from disk; a sequence folder that is
        # not there: exit 3, one line.
        root = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "fixtures", "a2d2")
        for dirpath, _, names in os.walk(root):
            for n in names:
                rel = os.path.relpath(os.path.join(dirpath, n), root)
                s3.put(os.path.join(dirpath, n), "datasets/a2d2/" + rel.replace(os.sep, "/"))
        seq = ["--sequence", "20180807_145028", "--quiet"]
        disk = os.path.join(tmp, "a2d2-disk.mcap")
        r = run(harl, ["import", "a2d2", root, "-o", disk, *seq], env)
        check(r.returncode == 0, f"import from disk: exit {r.returncode}: {r.stderr[-500:]}")
        r = run(harl, ["import", "a2d2", s3.url("datasets/a2d2"), "-o", s3.url("imported/a2d2.mcap"), *seq], env)
        if check(r.returncode == 0, f"import from the bucket: exit {r.returncode}: {r.stderr[-500:]}"):
            s3.get("imported/a2d2.mcap", os.path.join(tmp, "a2d2-s3.mcap"))
            check(messages(os.path.join(tmp, "a2d2-s3.mcap")) == messages(disk),
                  "import from the bucket: messages differ from the import from disk")
        r = run(harl, ["import", "a2d2", s3.url("datasets/none"), "-o", os.path.join(tmp, "none.mcap")], env)
        check(r.returncode == 3 and "s3://harl/datasets/none" in error_line(r) and len(r.stderr.splitlines()) == 1,
              f"import from a missing prefix: exit {r.returncode}: {r.stderr}")

        print(f"check_s3: {size / 1e6:.1f} MB log through moto (multipart, aborted, missing, refused, throttled), "
              f"batch of 4 in 2 shards, a SIGTERM mid-upload, conditional writes, watch over a prefix, "
              f"import a2d2 from the bucket; {len(s3.requests())} requests")
    for f in FAILS:
        print("FAIL", f)
    sys.exit(1 if FAILS else 0)


if __name__ == "__main__":
    main()
