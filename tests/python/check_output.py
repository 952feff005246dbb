#!/usr/bin/env python3
"""CI check that public tools read harl's output as INTERFACE.md promises.

    python3 tests/python/check_output.py IN.mcap OUT.mcap [--sidecar]

OUT is `harl label IN -o OUT` (with --sidecar: `harl label IN -o OUT --sidecar`), run
with the default configuration. Using only the public Python `mcap` reader and
`mcap_protobuf`'s DecoderFactory (the schema comes from OUT's embedded
FileDescriptorSet, no generated code), it checks:
- every `/harl/reward` message decodes as harl.v1.RewardLabel with the contract's
  field numbers; exactly one per frame tools/peer_label.py labels on IN, log_time equal
  to the frame's, `timestamp` equal to log_time; every field equal to the peer's
  within 1e-9 relative (1e-12 absolute near zero), optional fields present exactly
  when the peer has a value;
- the `harl` metadata record, with keys version, config_sha256 (64 hex digits), input;
- without --sidecar: every message (topic, log_time, publish_time, sequence, data),
  channel (topic, encoding, metadata, schema), schema (name, encoding, data),
  attachment and metadata record of IN is in OUT unchanged, and OUT adds nothing
  outside `/harl/...` but the `harl` metadata record;
- with --sidecar: OUT has only `/harl/...` channels;
- a seeking (indexed) read and a sequential read of OUT see the same messages.
Exit 0 printing "check_output: N labels OK", or 1 with one line per problem found.
"""

import argparse
import hashlib
import importlib.util
import math
import os
import re
import sys
from collections import Counter

from mcap.reader import make_reader
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap_protobuf.decoder import DecoderFactory

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
LABEL_TOPIC = "/harl/reward"
LABEL_SCHEMA = "harl.v1.RewardLabel"
# Field numbers are part of the outside contract (proto/harl/v1/reward.proto).
FIELD_NUMBERS = {
    "timestamp": 1, "reward": 2, "safety": 3, "efficiency": 4, "smoothness": 5, "unsafe": 6,
    "risk_probability": 7, "risk_total": 8, "risk_pedestrian": 9, "risk_crossing": 10,
    "risk_history": 11, "speed_mps": 12, "acceleration_mps2": 13, "dt_s": 14,
    "pedestrian_distance_m": 15, "action": 16,
}
OPTIONAL = ("pedestrian_distance_m", "action")
REL_TOL, ABS_TOL = 1e-9, 1e-12
MAX_REPORTED = 25


def load_peer():
    """tools/peer_label.py as a module."""
    path = os.path.join(REPO, "tools", "peer_label.py")
    spec = importlib.util.spec_from_file_location("peer_label", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


class Problems(list):
    def add(self, msg):
        self.append(msg)


def records(path):
    """Schemas, channels (by id), messages, attachments and metadata of a whole file
    read sequentially (no index), as tools reading a pipe would."""
    schemas, channels, messages, attachments, metadata = {}, {}, [], [], []
    with open(path, "rb") as f:
        for r in StreamReader(f, skip_magic=False).records:
            if isinstance(r, Schema):
                schemas[r.id] = r  # the summary repeats them: same id, same content
            elif isinstance(r, Channel):
                channels[r.id] = r
            elif isinstance(r, Message):
                messages.append(r)
            elif isinstance(r, Attachment):
                attachments.append(r)
            elif isinstance(r, Metadata):
                metadata.append(r)
    return schemas, channels, messages, attachments, metadata


def schema_key(s):
    return None if s is None else (s.name, s.encoding, bytes(s.data))


def channel_key(ch, schemas):
    return (ch.topic, ch.message_encoding, tuple(sorted(ch.metadata.items())),
            schema_key(schemas.get(ch.schema_id)))


def message_key(topic, m):
    return (topic, m.log_time, m.publish_time, m.sequence, hashlib.sha256(m.data).digest())


def close(a, b):
    return abs(a - b) <= max(REL_TOL * max(abs(a), abs(b)), ABS_TOL)


def read_labels(out_path, problems):
    """(log_time, decoded RewardLabel) of every /harl/reward message, via the seeking
    reader and mcap_protobuf's DecoderFactory; also returns the indexed message keys."""
    labels, indexed = [], Counter()
    factory = DecoderFactory()
    decoder = None
    with open(out_path, "rb") as f:
        reader = make_reader(f, decoder_factories=[factory])
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            indexed[message_key(channel.topic, message)] += 1
            if channel.topic != LABEL_TOPIC:
                continue
            if decoder is None:
                if channel.message_encoding != "protobuf" or schema is None \
                        or schema.encoding != "protobuf" or schema.name != LABEL_SCHEMA:
                    problems.add(f"{LABEL_TOPIC}: expected protobuf {LABEL_SCHEMA}, found message encoding "
                                 f"{channel.message_encoding!r}, schema "
                                 f"{(schema.name, schema.encoding) if schema else None}")
                    return labels, indexed
                decoder = factory.decoder_for(channel.message_encoding, schema)
                fields = {f.name: f.number for f in decoder(b"").DESCRIPTOR.fields}
                for name, number in FIELD_NUMBERS.items():
                    if fields.get(name) != number:
                        problems.add(f"{LABEL_SCHEMA} in {out_path}: field {name} has number "
                                     f"{fields.get(name)}, the contract says {number}")
                if problems:
                    return labels, indexed
            try:
                labels.append((message.log_time, decoder(message.data)))
            except Exception as e:
                problems.add(f"{LABEL_TOPIC} message at log_time {message.log_time}: does not decode: {e}")
    return labels, indexed


def check_labels(peer_labels, labels, problems):
    by_time = Counter(t for t, _ in labels)
    for t, n in by_time.items():
        if n > 1:
            problems.add(f"{LABEL_TOPIC}: {n} labels at log_time {t}, expected one")
    expected = {p["log_time_ns"]: p for p in peer_labels}
    for t in sorted(set(expected) - set(by_time)):
        problems.add(f"{LABEL_TOPIC}: no label for the frame at log_time {t} (the peer labels it)")
    for t in sorted(set(by_time) - set(expected)):
        problems.add(f"{LABEL_TOPIC}: label at log_time {t}, but the peer labels no frame there")
    for t, msg in sorted(labels, key=lambda x: x[0]):
        p = expected.get(t)
        if p is None:
            continue
        where = f"{LABEL_TOPIC} at log_time {t}"
        if not msg.HasField("timestamp"):
            problems.add(f"{where}: timestamp missing")
        elif msg.timestamp.seconds * 1_000_000_000 + msg.timestamp.nanos != t:
            problems.add(f"{where}: timestamp {msg.timestamp.seconds}s {msg.timestamp.nanos}ns != log_time")
        for name in FIELD_NUMBERS:
            if name == "timestamp":
                continue
            want = p[name]
            if name in OPTIONAL:
                has = msg.HasField(name)
                if has != (want is not None):
                    problems.add(f"{where}: {name} is {'present' if has else 'absent'}"
                                 f" ({getattr(msg, name) if has else ''}), peer: {want}")
                    continue
                if not has:
                    continue
            got = getattr(msg, name)
            if isinstance(want, bool):
                if bool(got) != want:
                    problems.add(f"{where}: {name} = {got}, peer: {want}")
            elif not close(float(got), float(want)):
                problems.add(f"{where}: {name} = {got!r}, peer: {want!r}")


def check_harl_metadata(in_path, in_meta, out_meta, problems):
    copied = {(m.name, tuple(sorted(m.metadata.items()))) for m in in_meta}  # a relabelled log's old record
    harl = [m for m in out_meta if m.name == "harl" and (m.name, tuple(sorted(m.metadata.items()))) not in copied]
    if len(harl) != 1:
        problems.add(f"expected one metadata record named 'harl', found {len(harl)}")
        return
    md = harl[0].metadata
    for key in ("version", "config_sha256", "input"):
        if not md.get(key):
            problems.add(f"metadata 'harl': key {key!r} missing or empty (keys: {sorted(md)})")
    sha = md.get("config_sha256", "")
    if sha and not re.fullmatch(r"[0-9a-f]{64}", sha):
        problems.add(f"metadata 'harl': config_sha256 {sha!r} is not 64 lowercase hex digits")
    inp = md.get("input", "")
    if inp and inp != "-" and os.path.basename(inp) != os.path.basename(in_path):
        problems.add(f"metadata 'harl': input {inp!r} does not name {os.path.basename(in_path)!r}")


def check_copy_through(in_recs, out_recs, problems):
    in_schemas, in_channels, in_msgs, in_att, in_meta = in_recs
    out_schemas, out_channels, out_msgs, out_att, out_meta = out_recs

    out_schema_keys = {schema_key(s) for s in out_schemas.values()}
    for s in in_schemas.values():
        if schema_key(s) not in out_schema_keys:
            problems.add(f"schema {s.name!r} ({s.encoding}, {len(s.data)} bytes) of IN is missing or changed in OUT")

    out_chan_keys = Counter(channel_key(c, out_schemas) for c in out_channels.values()
                            if not c.topic.startswith("/harl/"))
    in_chan_keys = Counter(channel_key(c, in_schemas) for c in in_channels.values())
    for k in in_chan_keys - out_chan_keys:
        problems.add(f"channel {k[0]!r} ({k[1]}, schema {k[3][0] if k[3] else None}) of IN is missing or changed in OUT")
    for k in out_chan_keys - in_chan_keys:
        problems.add(f"OUT has channel {k[0]!r} ({k[1]}) that IN does not have (only /harl/... may be added)")

    in_keys = Counter(message_key(in_channels[m.channel_id].topic, m) for m in in_msgs)
    out_keys = Counter(message_key(out_channels[m.channel_id].topic, m) for m in out_msgs
                       if not out_channels[m.channel_id].topic.startswith("/harl/"))
    missing, extra = in_keys - out_keys, out_keys - in_keys
    for k in sorted(missing)[:MAX_REPORTED]:
        problems.add(f"message of IN missing or changed in OUT: topic {k[0]}, log_time {k[1]}, "
                     f"publish_time {k[2]}, sequence {k[3]}")
    for k in sorted(extra)[:MAX_REPORTED]:
        problems.add(f"OUT has a message IN does not: topic {k[0]}, log_time {k[1]}, "
                     f"publish_time {k[2]}, sequence {k[3]}")
    if missing or extra:
        problems.add(f"{sum(missing.values())} input messages missing/changed, {sum(extra.values())} unexpected")

    def att_key(a):
        return (a.name, a.log_time, a.create_time, a.media_type, bytes(a.data))
    for k in Counter(map(att_key, in_att)) - Counter(map(att_key, out_att)):
        problems.add(f"attachment {k[0]!r} (log_time {k[1]}) of IN is missing or changed in OUT")
    for k in Counter(map(att_key, out_att)) - Counter(map(att_key, in_att)):
        problems.add(f"OUT has an attachment IN does not: {k[0]!r}")

    def meta_key(m):
        return (m.name, tuple(sorted(m.metadata.items())))
    in_mk = Counter(map(meta_key, in_meta))
    out_mk = Counter(meta_key(m) for m in out_meta if m.name != "harl" or meta_key(m) in in_mk)
    for k in in_mk - out_mk:
        problems.add(f"metadata record {k[0]!r} of IN is missing or changed in OUT")
    for k in out_mk - in_mk:
        problems.add(f"OUT has a metadata record IN does not: {k[0]!r}")


def check(in_path, out_path, sidecar):
    """Returns (number of labels, list of problems)."""
    problems = Problems()
    try:
        peer = load_peer()
        peer_labels, _ = peer.label_file(in_path)
    except Exception as e:
        return 0, [f"cannot compute the reference labels of {in_path} with tools/peer_label.py: {e}"]
    try:
        labels, indexed = read_labels(out_path, problems)
        out_recs = records(out_path)
    except Exception as e:
        return 0, [f"{out_path}: not readable with the mcap reader: {type(e).__name__}: {e}"]
    if problems:
        return len(labels), problems
    out_schemas, out_channels, out_msgs, _, out_meta = out_recs

    sequential = Counter(message_key(out_channels[m.channel_id].topic, m) for m in out_msgs)
    if sequential != indexed:
        problems.add(f"{out_path}: the indexed read sees {sum(indexed.values())} messages, the sequential "
                     f"read {sum(sequential.values())}, or different ones (summary / chunk indexes wrong?)")
    if not any(c.topic == LABEL_TOPIC for c in out_channels.values()):
        problems.add(f"{out_path}: no {LABEL_TOPIC} channel")
    check_labels(peer_labels, labels, problems)
    try:
        in_recs = records(in_path)
    except Exception as e:
        return len(labels), [f"{in_path}: not readable: {e}"]
    check_harl_metadata(in_path, in_recs[4], out_meta, problems)
    if sidecar:
        for c in out_channels.values():
            if not c.topic.startswith("/harl/"):
                problems.add(f"--sidecar output has input channel {c.topic!r}; expected only /harl/... channels")
    else:
        check_copy_through(in_recs, out_recs, problems)
    return len(labels), problems


def main(argv=None):
    ap = argparse.ArgumentParser(description="Check harl's output with the public mcap reader.")
    ap.add_argument("input", help="the log harl labelled")
    ap.add_argument("output", help="harl's output log")
    ap.add_argument("--sidecar", action="store_true", help="OUT was written with --sidecar")
    args = ap.parse_args(argv)
    n, problems = check(args.input, args.output, args.sidecar)
    if problems:
        for p in problems[:MAX_REPORTED * 3]:
            print(f"check_output: {p}", file=sys.stderr)
        if len(problems) > MAX_REPORTED * 3:
            print(f"check_output: ... and {len(problems) - MAX_REPORTED * 3} more", file=sys.stderr)
        print(f"check_output: FAILED ({len(problems)} problems)", file=sys.stderr)
        return 1
    print(f"check_output: {n} labels OK")
    return 0


if __name__ == "__main__":
    sys.exit(main())
