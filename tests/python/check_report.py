#!/usr/bin/env python3
"""CI check of `harl report` in a real browser (Debian's headless Chromium).

    python3 tests/python/check_report.py HARL_BINARY [SCREENSHOT.png]

Simulates 12 episodes in two settings, labels one log with --annotate and one without,
writes a report over both and the crossing fixture, and checks: the page refers to
nothing outside itself; Chromium loads it without console errors; in the DOM Chromium
rendered, every chart is there and holds its data (bars, lines, points), each episode
shown has its three charts, the thumbnails of c_t flips carry their overlays (from
/harl/annotations, and drawn from the semantic map for the log without them); the
crossing fixture's comparison with its two annotators (--human) and its disagreeing
frames are there; the
per-log frame counts and unsafe shares equal a count made here with the public mcap
reader. Saves a screenshot (default target/test-artifacts/report.png). Exit 0, or 1.
"""

import os
import re
import shutil
import subprocess
import sys
import tempfile
from html.parser import HTMLParser

from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
CHROMIUM_FLAGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--hide-scrollbars"]


class Figures(HTMLParser):
    """Counts the drawn elements inside each <figure class="plot">."""

    def __init__(self):
        super().__init__()
        self.figures, self.current, self.flips, self.overlays, self.thumb_images = [], None, 0, 0, 0
        self.depth = 0

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "figure" and a.get("class") == "plot":
            self.current = {"name": a["data-plot"], "marks": int(a["data-marks"]), "rect": 0, "polyline": 0,
                            "circle": 0, "path": 0}
            self.figures.append(self.current)
            self.depth = 1
        elif self.current is not None:
            if tag == "figure":
                self.depth += 1
            if tag in self.current:
                self.current[tag] += 1
        if tag == "div" and a.get("class") in ("flip", "flip disagreement"):
            self.flips += 1
        if tag == "polygon" and a.get("class") == "overlay":
            self.overlays += 1
        if tag == "image" and (a.get("href") or "").startswith("data:image/png;base64,"):
            self.thumb_images += 1

    def handle_endtag(self, tag):
        if tag == "figure" and self.current is not None:
            self.depth -= 1
            if self.depth == 0:
                self.current = None


def count_labels(path):
    frames = unsafe = 0
    with open(path, "rb") as f:
        for _, _, _, label in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                topics=["/harl/reward"]):
            frames += 1
            unsafe += int(label.unsafe)
    return frames, unsafe


def main():
    harl = sys.argv[1]
    shot = sys.argv[2] if len(sys.argv) > 2 else os.path.join(ROOT, "target", "test-artifacts", "report.png")
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if not chromium:
        sys.exit("check_report: Chromium is not installed (Debian package chromium)")
    fails = []
    with tempfile.TemporaryDirectory() as tmp:
        crossing = os.path.join(tmp, "crossing.labelled.mcap")
        subprocess.run([harl, "label", os.path.join(ROOT, "fixtures", "crossing.mcap"), "-o", crossing, "--quiet"],
                       check=True)
        logs = [crossing]
        for name, traffic, annotate in [("a", "high", True), ("b", "low", False)]:
            sim = os.path.join(tmp, f"{name}.mcap")
            subprocess.run([harl, "simulate", "-o", sim, "--episodes", "6", "--seed", "9", "--traffic", traffic,
                            "--occlusion", "full", "--policy", "mixed"], check=True, stderr=subprocess.DEVNULL)
            lab = os.path.join(tmp, f"{name}.labelled.mcap")
            subprocess.run([harl, "label", sim, "-o", lab, "--quiet"] + (["--annotate"] if annotate else []),
                           check=True)
            logs.append(lab)
        page = os.path.join(tmp, "report.html")
        human = [os.path.join(ROOT, "fixtures", "human", f) for f in
                 ["crossing.annotator-a.csv", "crossing.annotator-b.json"]]
        subprocess.run([harl, "report", *logs, "-o", page, "--human", human[0], "--human", human[1]], check=True)
        html = open(page, encoding="utf-8").read()

        # Self-contained: no script, stylesheet, image or frame from anywhere else.
        refs = re.findall(r'(?:src|href)="([^"]*)"', html)
        outside = [r for r in refs if not r.startswith("data:")]
        if outside or "<script" in html or "<link" in html:
            fails.append(f"the page refers outside itself: {outside[:5]}")

        profile = os.path.join(tmp, "profile")
        run = subprocess.run([chromium, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", "--enable-logging=stderr",
                              "--v=0", "--dump-dom", "file://" + page], capture_output=True, text=True, timeout=120)
        console = [line for line in run.stderr.splitlines() if "CONSOLE" in line or "Uncaught" in line]
        if run.returncode != 0 or console:
            fails.append(f"chromium: exit {run.returncode}, console: {console[:5]}")
        dom = Figures()
        dom.feed(run.stdout)
        os.makedirs(os.path.dirname(shot), exist_ok=True)
        subprocess.run([chromium, *CHROMIUM_FLAGS, f"--user-data-dir={profile}", "--window-size=1500,3000",
                        f"--screenshot={shot}", "file://" + page], capture_output=True, timeout=120)
        if not os.path.exists(shot) or os.path.getsize(shot) < 10_000:
            fails.append(f"no screenshot at {shot}")

        names = {f["name"]: f for f in dom.figures}
        expected = [f"{p}-hist-{t}" for p in ["all", "log0", "log1", "log2"]
                    for t in ["reward", "safety", "efficiency", "smoothness"]]
        expected += ["all-states", "all-state-action"]
        expected += [f"log{i}-ep{j}-{k}" for i in (1, 2) for j in range(6) for k in ["risk", "motion", "distance"]]
        expected += [f"log0-ep0-{k}" for k in ["risk", "motion", "distance"]]
        missing = [n for n in expected if n not in names]
        if missing:
            fails.append(f"charts missing from the rendered page: {missing}")
        for f in dom.figures:
            drawn = {"hist": f["rect"] - 1, "states": f["circle"], "state-action": f["circle"]}
            kind = "hist" if "-hist-" in f["name"] else f["name"].split("-", 1)[1] if f["name"].startswith("all-") else "line"
            have = drawn.get(kind, f["polyline"])
            if f["marks"] <= 0 and not f["name"].endswith("-distance"):
                fails.append(f"{f['name']}: no data")
            if have < f["marks"]:
                fails.append(f"{f['name']}: {have} drawn marks for {f['marks']} data marks")
        if names.get("all-states", {}).get("marks", 0) < 1000:
            fails.append(f"state view: {names.get('all-states')}")
        # The crossing fixture against its two annotators: their table, and its 9
        # disagreeing frames (tests/views.rs works them out) as thumbnails.
        section_c = html.split("<h2>" + logs[0])[1].split("<h2>")[0]
        if (section_c.count('class="flip disagreement"') != 9 or "<td>80</td><td>24</td><td>1</td><td>6</td><td>49</td>"
                not in section_c or "Fleiss' kappa over the 70 frames" not in section_c):
            fails.append("the crossing fixture's comparison with its annotators is not on the page")
        if sum('Against human labels' in part for part in html.split("<h2>")) != 1:
            fails.append("a comparison on a log the human files do not judge")
        if dom.flips < 22 or dom.thumb_images != dom.flips:
            fails.append(f"{dom.flips} flip thumbnails with {dom.thumb_images} images")
        if dom.overlays < 10:
            fails.append(f"{dom.overlays} overlay shapes on the thumbnails")
        # Overlays on the thumbnails of the log labelled without --annotate, too.
        section_b = html.split("<h2>" + logs[2])[1].split("<h2>")[0]
        if 'class="overlay"' not in section_b:
            fails.append("no overlays drawn from the semantic map for the log without /harl/annotations")

        for lab in logs:
            frames, unsafe = count_labels(lab)
            row = re.search(r"<tr><td class=\"l\">" + re.escape(lab) + r"</td><td>(\d+)</td><td>(\d+)</td><td>\d+</td>"
                            r"<td>([\d.]+)%</td>", html)
            if not row or int(row.group(2)) != frames or abs(float(row.group(3)) - 100 * unsafe / frames) > 0.051:
                fails.append(f"{lab}: table row {row and row.groups()} against {frames} frames, {unsafe} unsafe")
        print(f"report: {len(html)} B, {len(dom.figures)} charts rendered, {dom.flips} thumbnails, "
              f"{dom.overlays} overlay shapes; screenshot {shot}")
    for f in fails:
        print("FAIL", f)
    sys.exit(1 if fails else 0)


if __name__ == "__main__":
    main()
