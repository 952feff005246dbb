"""The peer's labels on the fixtures match the scenes make_fixtures.py drew.

    python3 -m unittest discover -s tests/python
"""

import contextlib
import glob
import io
import hashlib
import json
import math
import os
import sys
import tempfile
import unittest

from mcap.reader import make_reader

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import check_output  # noqa: E402

REPO = check_output.REPO
PEER = check_output.load_peer()
sys.path.insert(0, os.path.join(REPO, "fixtures"))
import make_fixtures  # noqa: E402

T0, MS = make_fixtures.T0, make_fixtures.MS
F = 1.7 * 112.0  # H * f at 224 px


def by_frame(labels, times):
    index = {t: i for i, t in enumerate(times)}
    return {index[lab["log_time_ns"]]: lab for lab in labels}


class CrossingTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        labels, cls.stats = PEER.label_file(os.path.join(REPO, "fixtures", "crossing.mcap"))
        cls.L = by_frame(labels, [T0 + 100 * MS * i for i in range(80)])

    def frames(self, key, value):
        return sorted(i for i, lab in self.L.items() if lab[key] == value)

    def test_every_frame_labelled(self):
        self.assertEqual(sorted(self.L), list(range(80)))
        self.assertTrue(all(lab["dt_s"] == 0.1 and lab["action"] is not None for lab in self.L.values()))

    def test_factors_per_phase(self):
        r = lambda *spans: sorted(i for a, b in spans for i in range(a, b + 1))  # noqa: E731
        self.assertEqual(self.frames("risk_pedestrian", 0.1), r((8, 15), (48, 53)))
        self.assertEqual(self.frames("risk_pedestrian", 1.0), r((16, 23), (56, 63), (72, 79)))
        self.assertEqual(self.frames("risk_crossing", 0.1), r((31, 39), (56, 63)))
        self.assertEqual(self.frames("risk_crossing", 0.5), r((40, 55)))
        self.assertEqual(self.frames("risk_history", 0.5), [24, 54, 64])
        self.assertEqual(self.frames("unsafe", True), r((16, 23), (54, 54), (56, 63), (72, 79)))

    def test_distances(self):
        L = self.L
        self.assertAlmostEqual(L[16]["pedestrian_distance_m"], F / 20)
        self.assertAlmostEqual(L[19]["pedestrian_distance_m"], F / 32)  # road blob, not the closer sidewalk one
        self.assertAlmostEqual(L[72]["pedestrian_distance_m"], F / 6)
        self.assertAlmostEqual(L[79]["pedestrian_distance_m"], F / 6)
        self.assertIsNone(L[54]["pedestrian_distance_m"])
        v = L[54]["speed_mps"]
        self.assertAlmostEqual(L[54]["safety"], -0.1 * v * v / 16.0)  # unseen hazard: 15 m

    def test_reward_terms(self):
        for lab in self.L.values():
            self.assertAlmostEqual(lab["reward"], lab["safety"] + lab["efficiency"] + lab["smoothness"])
            p = 1 / (1 + math.exp(-6 * (lab["risk_total"] - 0.75)))
            self.assertAlmostEqual(lab["risk_probability"], p)
            if lab["unsafe"]:
                self.assertEqual(lab["efficiency"], 0.0)
            else:
                self.assertEqual(lab["safety"], 0.0)
                self.assertAlmostEqual(lab["efficiency"], 0.05 * lab["speed_mps"])


class VariantsTest(unittest.TestCase):
    @classmethod
    def setUpClass(cls):
        labels, cls.stats = PEER.label_file(os.path.join(REPO, "fixtures", "variants.mcap"))
        cls.T = make_fixtures.VARIANT_TIMES
        cls.L = by_frame(labels, cls.T)

    def test_skips(self):
        self.assertEqual(sorted(self.L), [i for i in range(20) if i not in (8, 10, 11)])
        self.assertEqual((self.stats["skipped_no_map"], self.stats["skipped_no_sample"]), (1, 2))

    def test_history_across_skips(self):
        hist = sorted(i for i, lab in self.L.items() if lab["risk_history"] == 0.5)
        self.assertEqual(hist, [5, 9, 12, 17])  # 9: frame 8 left the bank alone; 12: frame 11 updated it

    def test_unsafe_and_distances(self):
        L = self.L
        self.assertEqual(sorted(i for i, lab in L.items() if lab["unsafe"]), [1, 2, 3, 4, 15, 16, 17, 19])
        for i, d in {1: 14.0, 2: 11.0, 3: 8.0, 7: 20.0, 15: 9.0, 16: 7.5, 19: 3.0}.items():
            self.assertEqual(L[i]["pedestrian_distance_m"], d)
        v = L[4]["speed_mps"]
        self.assertEqual(L[4]["pedestrian_distance_m"], 0.0)  # collision
        self.assertAlmostEqual(L[4]["safety"], -(0.1 * v * v + 10.0))
        self.assertIsNone(L[17]["pedestrian_distance_m"])

    def test_actions_and_dt(self):
        for i, lab in self.L.items():
            self.assertEqual(lab["action"] is None, i % 2 == 1)
        self.assertAlmostEqual(self.L[0]["dt_s"], (self.T[1] - self.T[0]) / 1e9)
        self.assertAlmostEqual(self.L[9]["dt_s"], (self.T[9] - self.T[8]) / 1e9)


class BadInputTest(unittest.TestCase):
    def test_bad_logs_are_rejected(self):
        for name in ("truncated", "corrupt_chunk", "no_speed", "undecodable", "raw_size_mismatch", "not_mcap"):
            with self.subTest(name):
                with self.assertRaises(PEER.PeerError):
                    PEER.label_file(os.path.join(REPO, "fixtures", "bad", name + ".mcap"))


class ReadingTest(unittest.TestCase):
    def test_same_messages_and_order_as_the_public_reader(self):
        """The peer's own heap merge yields what make_reader(f).iter_messages yields (ties
        in file order), and fails where it fails."""
        def read(it):
            try:
                return [(c.topic, s.name if s else None, m.log_time, m.publish_time, m.sequence,
                         hashlib.sha256(m.data).digest()) for s, c, m in it]
            except Exception as e:
                return type(e).__name__

        def public(f, topics):
            yield from make_reader(f).iter_messages(topics=topics)

        logs = [os.path.join(REPO, "fixtures", n + ".mcap") for n in ("crossing", "variants")]
        logs += sorted(glob.glob(os.path.join(REPO, "fixtures", "bad", "*.mcap")))
        for path in logs:
            for topics in (list(PEER.TOPICS.values()), ["/imu", "/camera/image"]):
                with self.subTest(os.path.basename(path), topics=topics):
                    with open(path, "rb") as f:
                        want = read(public(f, topics))
                    with open(path, "rb") as f:
                        got = read(PEER.iter_messages(f, topics))
                    self.assertEqual(got, want)
                    if "bad" not in path:
                        self.assertGreater(len(want), 100)

    def test_command_line_out(self):
        """--out streams the same labels label_file returns; no file on bad input."""
        crossing = os.path.join(REPO, "fixtures", "crossing.mcap")
        labels, _ = PEER.label_file(crossing)
        with tempfile.TemporaryDirectory() as d, contextlib.redirect_stdout(io.StringIO()), \
                contextlib.redirect_stderr(io.StringIO()):
            out = os.path.join(d, "labels.jsonl")
            self.assertEqual(PEER.main([crossing, "--out", out]), 0)
            with open(out) as f:
                self.assertEqual(f.read(), "".join(json.dumps(lab) + "\n" for lab in labels))
            bad = os.path.join(d, "bad.jsonl")
            self.assertEqual(PEER.main([os.path.join(REPO, "fixtures", "bad", "no_speed.mcap"), "--out", bad]), 3)
            self.assertEqual(sorted(os.listdir(d)), ["labels.jsonl"])


if __name__ == "__main__":
    unittest.main()
