"""Tests of check_output.py on the real harl binary's output: `harl label` (full and
--sidecar) on the fixture logs must pass, and each kind of damage, made by rewriting
that real output with the public mcap reader and writer, must be caught with a clear
message.

    python3 -m unittest discover -s tests/python

The binary is $HARL_BIN, default target/debug/harl (a relative path is taken from the
repository root). Without it these tests are skipped, saying so.
"""

import os
import re
import subprocess
import sys
import tempfile
import unittest

from google.protobuf.descriptor_pb2 import FileDescriptorSet
from mcap.reader import make_reader
from mcap.records import Channel, Schema
from mcap.writer import Writer
from mcap_protobuf.decoder import DecoderFactory

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import check_output  # noqa: E402

REPO = check_output.REPO
LOGS = {name: os.path.join(REPO, "fixtures", name + ".mcap") for name in ("crossing", "variants")}
HARL_BIN = os.path.join(REPO, os.environ.get("HARL_BIN") or os.path.join("target", "debug", "harl"))

_tmp = None
OUTPUTS = {}  # (log name, sidecar) -> path of harl's output


def setUpModule():
    global _tmp
    if not (os.path.isfile(HARL_BIN) and os.access(HARL_BIN, os.X_OK)):
        raise unittest.SkipTest(f"harl binary not found at {HARL_BIN}: build it (cargo build --bin harl) "
                                f"or point HARL_BIN at it; check_output is not tested on real output")
    _tmp = tempfile.TemporaryDirectory(prefix="test_check_output.")
    for name, log in LOGS.items():
        for sidecar in (False, True):
            out = os.path.join(_tmp.name, f"{name}{'.sidecar' if sidecar else ''}.mcap")
            cmd = [HARL_BIN, "label", log, "-o", out, "--quiet"] + (["--sidecar"] if sidecar else [])
            r = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
            if r.returncode != 0:
                raise RuntimeError(f"{' '.join(cmd)} exited {r.returncode}: {r.stderr.strip()}")
            OUTPUTS[name, sidecar] = out


def tearDownModule():
    if _tmp is not None:
        _tmp.cleanup()


class Log:
    """Every record of an MCAP file, read with the public reader, to damage and write
    back with the public writer."""

    def __init__(self, path):
        self.schemas, self.channels, msgs, self.attachments, self.metadata = check_output.records(path)
        with open(path, "rb") as f:
            header = make_reader(f).get_header()
        self.profile, self.library = header.profile, header.library
        # [channel id, log_time, publish_time, sequence, data], in file order
        self.messages = [[m.channel_id, m.log_time, m.publish_time, m.sequence, bytes(m.data)] for m in msgs]

    def topic(self, m):
        return self.channels[m[0]].topic

    def on(self, topic):
        """The messages of one topic, in file order (the lists themselves, to edit)."""
        return [m for m in self.messages if self.topic(m) == topic]

    def label_class(self):
        """harl.v1.RewardLabel as generated from the output's embedded schema."""
        ch = next(c for c in self.channels.values() if c.topic == check_output.LABEL_TOPIC)
        decoder = DecoderFactory().decoder_for(ch.message_encoding, self.schemas[ch.schema_id])
        return type(decoder(b""))

    def edit_label(self, k, edit):
        """Decodes the k-th label, applies edit(msg) and encodes it again."""
        m = self.on(check_output.LABEL_TOPIC)[k]
        msg = self.label_class().FromString(m[4])
        edit(msg)
        m[4] = msg.SerializeToString()

    def write(self, path):
        with open(path, "wb") as f:
            w = Writer(f)
            w.start(profile=self.profile, library=self.library)
            sid = {k: w.register_schema(s.name, s.encoding, s.data) for k, s in self.schemas.items()}
            cid = {k: w.register_channel(c.topic, c.message_encoding, sid.get(c.schema_id, 0), c.metadata)
                   for k, c in self.channels.items()}
            for channel_id, log_time, publish_time, sequence, data in self.messages:
                w.add_message(cid[channel_id], log_time, data, publish_time, sequence)
            for a in self.attachments:
                w.add_attachment(a.create_time, a.log_time, a.name, a.media_type, a.data)
            for m in self.metadata:
                w.add_metadata(m.name, m.metadata)
            w.finish()


class CheckOutputTest(unittest.TestCase):
    def check(self, name, sidecar, damage=None, check_sidecar=None):
        """check_output on harl's output of fixtures/NAME.mcap, rewritten with damage(log)
        when given; returns (labels, problems)."""
        out = OUTPUTS[name, sidecar]
        with tempfile.TemporaryDirectory() as d:
            if damage is not None:
                log = Log(out)
                damage(log)
                out = os.path.join(d, "damaged.mcap")
                log.write(out)
            return check_output.check(LOGS[name], out, sidecar if check_sidecar is None else check_sidecar)

    def assertPasses(self, name, sidecar, damage=None):
        n, problems = self.check(name, sidecar, damage)
        self.assertEqual(problems, [])
        self.assertGreater(n, 0)
        return n

    def assertFails(self, name, sidecar, pattern, damage=None, check_sidecar=None):
        _, problems = self.check(name, sidecar, damage, check_sidecar)
        self.assertTrue(problems, "damage not detected")
        self.assertTrue(any(re.search(pattern, p) for p in problems), problems)

    # ------------------------------------------------------------ good output
    def test_real_outputs_pass(self):
        for name in LOGS:
            for sidecar in (False, True):
                with self.subTest(name, sidecar=sidecar):
                    n = self.assertPasses(name, sidecar)
                    self.assertEqual(n, {"crossing": 80, "variants": 17}[name])

    def test_unchanged_rewrite_passes(self):
        """The rewriting itself damages nothing: every failure below is its damage's."""
        for name in LOGS:
            for sidecar in (False, True):
                with self.subTest(name, sidecar=sidecar):
                    self.assertPasses(name, sidecar, damage=lambda log: None)

    def test_full_output_is_not_a_sidecar(self):
        self.assertFails("crossing", False, "expected only /harl", check_sidecar=True)

    def test_sidecar_is_not_a_full_output(self):
        self.assertFails("variants", True, "missing or changed in OUT", check_sidecar=False)

    # ------------------------------------------------------------ labels
    def test_dropped_label(self):
        def drop(log):
            log.messages.remove(log.on(check_output.LABEL_TOPIC)[7])
        for sidecar in (False, True):
            with self.subTest(sidecar=sidecar):
                self.assertFails("crossing", sidecar, r"no label for the frame at log_time \d+", drop)

    def test_shifted_label_log_time(self):
        def shift(log):
            log.on(check_output.LABEL_TOPIC)[5][1] += 1
        self.assertFails("crossing", False, "label at log_time .* but the peer labels no frame there", shift)
        self.assertFails("crossing", False, "no label for the frame at log_time", shift)

    def test_changed_reward(self):
        def edit(msg):
            msg.reward *= 1 + 1e-7
        self.assertFails("crossing", False, r"log_time \d+: reward = ",
                         lambda log: log.edit_label(3, edit))
        self.assertFails("variants", True, r"log_time \d+: reward = ",
                         lambda log: log.edit_label(0, edit))

    def test_reward_within_tolerance(self):
        def edit(msg):
            msg.reward *= 1 + 1e-12
        self.assertPasses("crossing", False, lambda log: log.edit_label(3, edit))

    def test_optional_presence(self):
        def damage(log):
            log.edit_label(0, lambda msg: setattr(msg, "pedestrian_distance_m", 15.0))  # no pedestrian
            log.edit_label(1, lambda msg: msg.ClearField("action"))
        self.assertFails("crossing", False, "pedestrian_distance_m is present", damage)
        self.assertFails("crossing", False, "action is absent", damage)

    def test_renumbered_field(self):
        def renumber(log):
            ch = next(c for c in log.channels.values() if c.topic == check_output.LABEL_TOPIC)
            old = log.schemas[ch.schema_id]
            fds = FileDescriptorSet.FromString(old.data)
            msg = next(m for fd in fds.file for m in fd.message_type if m.name == "RewardLabel")
            next(f for f in msg.field if f.name == "reward").number = 20
            log.schemas[ch.schema_id] = Schema(id=old.id, name=old.name, encoding=old.encoding,
                                               data=fds.SerializeToString())
        for sidecar in (False, True):
            with self.subTest(sidecar=sidecar):
                self.assertFails("crossing", sidecar, "field reward has number 20, the contract says 2", renumber)

    # ------------------------------------------------------------ copy-through
    def test_dropped_input_message(self):
        def drop(log):
            log.messages.remove(log.on("/imu")[100])
        self.assertFails("crossing", False, "message of IN missing or changed in OUT: topic /imu", drop)

    def test_altered_input_message(self):
        def alter(log):
            m = log.on("/camera/semantic")[10]
            m[4] = m[4][:-1] + bytes([m[4][-1] ^ 1])
        self.assertFails("crossing", False, "message of IN missing or changed in OUT: topic /camera/semantic", alter)
        self.assertFails("crossing", False, "OUT has a message IN does not: topic /camera/semantic", alter)

    def test_changed_publish_time(self):
        def alter(log):
            log.on("/vehicle/speed")[7][2] += 1
        self.assertFails("crossing", False, "message of IN missing or changed in OUT: topic /vehicle/speed", alter)

    def test_dropped_attachment(self):
        def drop(log):
            log.attachments = [a for a in log.attachments if a.name != "notes.txt"]
        self.assertFails("variants", False, "attachment 'notes.txt'", drop)

    # ------------------------------------------------------------ records
    def test_dropped_harl_metadata(self):
        def drop(log):
            log.metadata = [m for m in log.metadata if m.name != "harl"]
        for name in LOGS:
            for sidecar in (False, True):
                with self.subTest(name, sidecar=sidecar):
                    self.assertFails(name, sidecar, "expected one metadata record named 'harl', found 0", drop)

    def test_sidecar_with_other_channel(self):
        def add(log):
            cid = max(log.channels) + 1
            log.channels[cid] = Channel(id=cid, topic="/camera/extra", message_encoding="json", schema_id=0,
                                        metadata={})
            log.messages.append([cid, log.messages[0][1], log.messages[0][1], 0, b"{}"])
        self.assertFails("variants", True, "--sidecar output has input channel '/camera/extra'", add)


if __name__ == "__main__":
    unittest.main()
