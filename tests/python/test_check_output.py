"""Tests of check_output.py itself, before harl exists: a stand-in for harl written in
Python (mock_harl: copy IN through, add /harl/reward from the peer's labels) must
pass, and each kind of damage must be caught.

    python3 -m unittest discover -s tests/python
"""

import os
import re
import sys
import tempfile
import unittest

from google.protobuf import descriptor_pb2, descriptor_pool, message_factory
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.writer import Writer
from mcap_protobuf.schema import register_schema

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import check_output  # noqa: E402

REPO = check_output.REPO
CROSSING = os.path.join(REPO, "fixtures", "crossing.mcap")
VARIANTS = os.path.join(REPO, "fixtures", "variants.mcap")
PEER = check_output.load_peer()


def reward_label_class(renumber=None):
    """harl.v1.RewardLabel built at run time from proto/harl/v1/reward.proto (no protoc
    here). renumber={"field": n} gives a contract-breaking variant."""
    with open(os.path.join(REPO, "proto", "harl", "v1", "reward.proto")) as f:
        text = f.read()
    body = re.search(r"message RewardLabel \{(.*?)\n\}", text, re.S).group(1)
    fdp = descriptor_pb2.FileDescriptorProto(name="harl/v1/reward.proto", package="harl.v1", syntax="proto3",
                                             dependency=["google/protobuf/timestamp.proto"])
    msg = fdp.message_type.add(name="RewardLabel")
    F = descriptor_pb2.FieldDescriptorProto
    for opt, typ, name, num in re.findall(r"^\s*(optional\s+)?([\w.]+)\s+(\w+)\s*=\s*(\d+);", body, re.M):
        f = msg.field.add(name=name, number=(renumber or {}).get(name, int(num)), label=F.LABEL_OPTIONAL)
        if typ == "google.protobuf.Timestamp":
            f.type, f.type_name = F.TYPE_MESSAGE, ".google.protobuf.Timestamp"
        else:
            f.type = {"double": F.TYPE_DOUBLE, "bool": F.TYPE_BOOL}[typ]
        if opt:  # proto3 optional: a synthetic one-field oneof
            f.proto3_optional = True
            f.oneof_index = len(msg.oneof_decl)
            msg.oneof_decl.add(name="_" + name)
    pool = descriptor_pool.DescriptorPool()
    ts = descriptor_pb2.FileDescriptorProto()
    Timestamp.DESCRIPTOR.file.CopyToProto(ts)
    pool.Add(ts)
    pool.Add(fdp)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("harl.v1.RewardLabel"))


def mock_harl(in_path, out_path, sidecar=False, renumber=None, edit_labels=None, drop_message=None,
              change_publish_time=None, harl_metadata=True, drop_attachments=False):
    """Writes what `harl label IN -o OUT [--sidecar]` should write (with optional damage)."""
    schemas, channels, messages, attachments, metadata = check_output.records(in_path)
    labels, _ = PEER.label_file(in_path)
    if edit_labels:
        labels = edit_labels([dict(x) for x in labels])
    Label = reward_label_class(renumber)
    with open(out_path, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="mock harl")
        if not sidecar:
            sid = {k: w.register_schema(s.name, s.encoding, s.data) for k, s in schemas.items()}
            cid = {k: w.register_channel(c.topic, c.message_encoding, sid.get(c.schema_id, 0), c.metadata)
                   for k, c in channels.items()}
            for n, m in enumerate(messages):
                if n == drop_message:
                    continue
                pt = m.publish_time + (1 if n == change_publish_time else 0)
                w.add_message(cid[m.channel_id], m.log_time, m.data, pt, m.sequence)
        ch = w.register_channel("/harl/reward", "protobuf", register_schema(w, Label))
        for lab in labels:
            msg = Label()
            msg.timestamp.seconds, msg.timestamp.nanos = lab["timestamp"]["seconds"], lab["timestamp"]["nanos"]
            for name in check_output.FIELD_NUMBERS:
                if name != "timestamp" and lab[name] is not None:
                    setattr(msg, name, lab[name])
            w.add_message(ch, lab["log_time_ns"], msg.SerializeToString(), lab["log_time_ns"])
        if not sidecar:
            if not drop_attachments:
                for a in attachments:
                    w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
            for m in metadata:
                w.add_metadata(m.name, m.metadata)
        if harl_metadata:
            w.add_metadata("harl", {"version": "0.1.0", "config_sha256": "0" * 64,
                                    "input": os.path.basename(in_path)})
        w.finish()


class CheckOutputTest(unittest.TestCase):
    def run_check(self, in_path, sidecar=False, check_sidecar=None, **damage):
        with tempfile.TemporaryDirectory() as d:
            out = os.path.join(d, "out.mcap")
            mock_harl(in_path, out, sidecar=sidecar, **damage)
            return check_output.check(in_path, out, sidecar if check_sidecar is None else check_sidecar)

    def assertPasses(self, in_path, **kw):
        n, problems = self.run_check(in_path, **kw)
        self.assertEqual(problems, [])
        self.assertGreater(n, 0)

    def assertFails(self, in_path, pattern, **kw):
        _, problems = self.run_check(in_path, **kw)
        self.assertTrue(problems, "damage not detected")
        self.assertTrue(any(re.search(pattern, p) for p in problems), problems)

    def test_good_outputs_pass(self):
        self.assertPasses(CROSSING)
        self.assertPasses(VARIANTS)
        self.assertPasses(CROSSING, sidecar=True)
        self.assertPasses(VARIANTS, sidecar=True)

    def test_full_output_is_not_a_sidecar(self):
        self.assertFails(CROSSING, "expected only /harl", check_sidecar=True)

    def test_sidecar_is_not_a_full_output(self):
        self.assertFails(VARIANTS, "missing or changed in OUT", sidecar=True, check_sidecar=False)

    def test_wrong_value(self):
        def edit(labels):
            labels[3]["reward"] *= 1 + 1e-7
            return labels
        self.assertFails(CROSSING, "reward = ", edit_labels=edit)

    def test_value_within_tolerance(self):
        def edit(labels):
            labels[3]["reward"] *= 1 + 1e-12
            return labels
        self.assertPasses(CROSSING, edit_labels=edit)

    def test_optional_presence(self):
        def edit(labels):
            labels[0]["pedestrian_distance_m"] = 15.0  # frame 0 has no pedestrian
            labels[1]["action"] = None
            return labels
        self.assertFails(CROSSING, "pedestrian_distance_m is present", edit_labels=edit)
        self.assertFails(CROSSING, "action is absent", edit_labels=edit)

    def test_missing_and_extra_labels(self):
        self.assertFails(CROSSING, "no label for the frame", edit_labels=lambda ls: ls[1:])
        self.assertFails(CROSSING, "labels at log_time", edit_labels=lambda ls: ls + ls[-1:])

        def shift(labels):
            labels[5]["log_time_ns"] += 1
            return labels
        self.assertFails(CROSSING, "peer labels no frame there", edit_labels=shift)

    def test_renumbered_field(self):
        self.assertFails(CROSSING, "field reward has number 20", renumber={"reward": 20})

    def test_copy_through(self):
        self.assertFails(CROSSING, "message of IN missing", drop_message=100)
        self.assertFails(CROSSING, "message of IN missing", change_publish_time=7)
        self.assertFails(VARIANTS, "attachment 'notes.txt'", drop_attachments=True)

    def test_harl_metadata(self):
        self.assertFails(CROSSING, "metadata record named 'harl'", harl_metadata=False)


if __name__ == "__main__":
    unittest.main()
