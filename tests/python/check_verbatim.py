#!/usr/bin/env python3
"""CI check of the verbatim copy-through (output.copy_chunks, the default).

    python3 tests/python/check_verbatim.py HARL_BINARY

From two fixture logs (fixtures/crossing.mcap, written by the Python mcap writer, and
fixtures/sim_low_full.mcap, written by harl's simulator) it writes variants with the
public Python mcap writer: zstd, lz4 and uncompressed chunks, small chunks, no chunks
at all, an attachment and extra metadata, and logs labelled before (harl's own output,
and that output re-chunked so old labels share chunks with camera frames). Each is
labelled with the verbatim writer and, as the reference, with copy_chunks = false.
For every variant it checks:
- tests/python/check_output.py passes (every input record unchanged, labels equal to
  the Python peer's, indexed and sequential reads agree);
- every input chunk that holds no earlier labels is in the output byte for byte
  (compression, records); chunks that do are written anew without the old labels;
- the labels equal those of the re-writing run, message for message;
- a second run at --threads 1 writes the same bytes (and the re-writing run too): where
  harl's messages go follows from the input, not from the stages' timing;
- the TypeScript reader (@mcap/core, tests/ts/read_mcap.mjs) reads the output through
  its indexes and as a stream, CRCs checked, to the same messages the Python reader
  sees; the statistics record counts what is there.
Exit 0 printing one line per variant, or 1 with the problems found.
"""

import hashlib
import json
import os
import subprocess
import sys
import tempfile
from collections import Counter

from mcap.reader import make_reader
from mcap.records import Chunk
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
LABEL = "/harl/reward"
sys.path.insert(0, os.path.join(REPO, "tools"))
import mcap_copy  # noqa: E402


def rewrite(src, dst, compression=CompressionType.ZSTD, chunk_size=1024 * 1024,
            chunking=True, extras=False):
    """Copies every message of SRC into DST with the Python writer's settings."""
    def finish(w):
        w.add_attachment(1, 2, "calibration.yaml", "application/yaml", b"fx: 1000\n" * 50)
        w.add_metadata("vehicle", {"id": "test-7", "fleet": "ci"})

    mcap_copy.copy(src, dst, compression=compression, chunk_size=chunk_size, chunking=chunking,
                   library="check_verbatim", finish=finish if extras else None)


def chunks(path):
    """(compression, records) of every chunk record, and whether the file is chunked."""
    with open(path, "rb") as f:
        out = [(r.compression, bytes(r.data)) for r in
               StreamReader(f, emit_chunks=True, validate_crcs=True).records
               if isinstance(r, Chunk)]
    return out


def digest(path, sorted_=False):
    """Per topic: count, and sha256 over "log_time sequence sha256(data)" lines in file
    order (or sorted), as tests/ts/read_mcap.mjs computes it."""
    lines = {}
    with open(path, "rb") as f:
        for _, channel, m in make_reader(f).iter_messages(log_time_order=False):
            data = hashlib.sha256(m.data).hexdigest()
            lines.setdefault(channel.topic, []).append(f"{m.log_time} {m.sequence} {data}")
    out = {}
    for t in sorted(lines):
        ls = sorted(lines[t]) if sorted_ else lines[t]
        out[t] = [len(ls), hashlib.sha256("\n".join(ls).encode()).hexdigest()]
    return out


def labels(path):
    with open(path, "rb") as f:
        return [(m.log_time, bytes(m.data)) for _, _, m in
                make_reader(f).iter_messages(topics=[LABEL], log_time_order=True)]


def inner_topics(path):
    """For each chunk of PATH, in order, the set of topics its messages are on."""
    import io

    import zstandard
    import lz4.frame
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    topics = {c.id: c.topic for c in summary.channels.values()}
    result = []
    for compression, data in chunks(path):
        raw = {"zstd": lambda d: zstandard.ZstdDecompressor().stream_reader(io.BytesIO(d)).read(),
               "lz4": lz4.frame.decompress, "": bytes}[compression](data)
        seen, pos = set(), 0
        while pos + 9 <= len(raw):
            opcode, length = raw[pos], int.from_bytes(raw[pos + 1:pos + 9], "little")
            if opcode == 0x05:  # Message: channel id first
                seen.add(topics.get(int.from_bytes(raw[pos + 9:pos + 11], "little"), "?"))
            pos += 9 + length
        result.append(seen)
    return result


def main():
    harl = os.path.abspath(sys.argv[1])
    problems = []
    with tempfile.TemporaryDirectory() as tmp:
        ref_config = os.path.join(tmp, "rewrite.toml")
        cfg = subprocess.run([harl, "config"], check=True, capture_output=True, text=True).stdout
        with open(ref_config, "w") as f:
            f.write(cfg.replace("copy_chunks = true", "copy_chunks = false"))
        if "copy_chunks = false" not in open(ref_config).read():
            print("check_verbatim: `harl config` has no `copy_chunks = true`")
            return 1

        other_config = os.path.join(tmp, "other.toml")
        with open(other_config, "w") as f:
            f.write("[reward]\nzeta = 0.2\neta = 5.0\neps = 2.0\nmu = 0.1\nxi = 0.25\n")
        variants = {}
        for base in ["crossing", "sim_low_full"]:
            src = os.path.join(REPO, "fixtures", f"{base}.mcap")
            for name, kw in [
                ("zstd", {}),
                ("lz4", {"compression": CompressionType.LZ4}),
                ("none", {"compression": CompressionType.NONE}),
                ("small", {"chunk_size": 4096}),
                ("unchunked", {"chunking": False}),
                ("extras", {"extras": True}),
            ]:
                path = os.path.join(tmp, f"{base}.{name}.mcap")
                rewrite(src, path, **kw)
                variants[f"{base}.{name}"] = path
            # Labelled before: harl's own output, and that output re-chunked. Under
            # other reward weights, so that no chunk of old labels is one this run
            # writes anew (harl's output is deterministic: under the same configuration
            # it writes those very chunks again, and this check could not tell).
            once = os.path.join(tmp, f"{base}.labelled.mcap")
            subprocess.run([harl, "label", src, "-o", once, "--quiet", "--config", other_config],
                           check=True)
            variants[f"{base}.relabel"] = once
            mixed = os.path.join(tmp, f"{base}.mixed.mcap")
            rewrite(once, mixed)
            variants[f"{base}.relabel-mixed"] = mixed

        for name, path in variants.items():
            out = os.path.join(tmp, f"{name}.out.mcap")
            ref = os.path.join(tmp, f"{name}.ref.mcap")
            subprocess.run([harl, "label", path, "-o", out, "--quiet"], check=True)
            subprocess.run([harl, "label", path, "-o", ref, "--quiet", "--config", ref_config],
                           check=True)
            bad = []
            for first, extra in ((out, []), (ref, ["--config", ref_config])):
                again = first + ".again"
                subprocess.run([harl, "label", path, "-o", again, "--quiet", "--threads", "1"]
                               + extra, check=True)
                with open(first, "rb") as a, open(again, "rb") as b:
                    if a.read() != b.read():
                        bad.append(f"a second run at --threads 1 wrote other bytes than "
                                   f"{os.path.basename(first)}")
            if "relabel" not in name:
                r = subprocess.run([sys.executable, os.path.join(REPO, "tests", "python",
                                    "check_output.py"), path, out], capture_output=True, text=True)
                if r.returncode != 0:
                    bad.append("check_output: " + (r.stdout + r.stderr).strip().replace("\n", "; "))
            ins, outs = chunks(path), chunks(out)
            in_topics = inner_topics(path)
            keep = [c for c, t in zip(ins, in_topics) if LABEL not in t]
            have = Counter(outs)
            missing = sum(1 for c in keep if have[c] == 0)
            if missing:
                bad.append(f"{missing} of {len(keep)} input chunks not in the output verbatim")
            out_topics = inner_topics(out)
            copied = sum(1 for c in outs if c in set(keep))
            if any(LABEL in t for c, t in zip(outs, out_topics) if c in set(ins)):
                bad.append("an input chunk with old labels was copied")
            if labels(out) != labels(ref):
                bad.append("labels differ from the re-writing run's")
            d = digest(out)
            if {k: v for k, v in d.items() if k != LABEL} != {
                    k: v for k, v in digest(ref).items() if k != LABEL}:
                bad.append("input messages differ from the re-writing run's")
            ts = subprocess.run(["node", os.path.join(REPO, "tests", "ts", "read_mcap.mjs"), out],
                                capture_output=True, text=True)
            if ts.returncode != 0:
                bad.append("TypeScript reader: " + ts.stderr.strip().splitlines()[-1:][0]
                           if ts.stderr.strip() else "TypeScript reader failed")
            else:
                t = json.loads(ts.stdout)
                if t["indexed"] != digest(out, sorted_=True) or t["stream"] != d:
                    bad.append("the TypeScript reader sees other messages than the Python one")
                total = sum(v[0] for v in d.values())
                st = t["statistics"] or {}
                if st.get("messages") != total or st.get("chunks") != len(outs) \
                        or t["chunk_indexes"] != len(outs):
                    bad.append(f"statistics {st} / {t['chunk_indexes']} chunk indexes, "
                               f"found {total} messages in {len(outs)} chunks")
                if t["metadata"].count("harl") != 1:
                    bad.append(f"metadata records {t['metadata']}")
            if bad:
                problems.extend(f"{name}: {b}" for b in bad)
            else:
                print(f"check_verbatim: {name}: {copied} of {len(ins)} input chunks copied verbatim, "
                      f"{len(outs) - copied} written by harl; {sum(v[0] for v in d.values())} "
                      f"messages read alike by Python and TypeScript")
    for p in problems:
        print(f"check_verbatim: {p}")
    return 1 if problems else 0


if __name__ == "__main__":
    sys.exit(main())
