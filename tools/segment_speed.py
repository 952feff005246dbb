#!/usr/bin/env python3
"""PyTorch's CPU training speed on harl's ResNet18-UNet, beside `harl-train segment`'s.

    python3 tools/segment_speed.py [--width 0.25] [--batch 8] [--steps 20] [--threads 2]
        [--size 224] [--harl-train BIN --data LOG... [--rounds 3]]

With --harl-train, the two alternate round by round in one run: `harl-train segment`
trains on the logs for --steps steps (no validation; its summary's frames/s, the
reading of the logs on their own thread included), then PyTorch trains the same
network the same number of steps on random frames in memory; the best round of each
is printed with their ratio. --size below 224 trains both on square crops of that side
(`harl-train segment --crop`).

Builds the same network as `crates/harl-train/src/segment/unet.rs` (and
`tools/make_unet.py`): ResNet18 encoder on one grey channel, five nearest-x2 decoder
blocks with skips, batch norm after every convolution but the head, and trains it with
the same loss (cross-entropy plus soft Dice over the classes present) and Adam at 1e-3
on random frames and maps of the same shape. Prints frames per second over the steps
after the first two (warm-up). Needs torch.
"""

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import torch
import torch.nn as nn
import torch.nn.functional as F


def ch(n, width):
    return max(1, int(round(n * width)))


class ConvBn(nn.Sequential):
    def __init__(self, i, o, k, stride=1):
        super().__init__(nn.Conv2d(i, o, k, stride, k // 2, bias=False), nn.BatchNorm2d(o))


class Basic(nn.Module):
    def __init__(self, i, o, stride):
        super().__init__()
        self.c1 = ConvBn(i, o, 3, stride)
        self.c2 = ConvBn(o, o, 3)
        self.down = ConvBn(i, o, 1, stride) if stride != 1 or i != o else None

    def forward(self, x):
        h = self.c2(F.relu(self.c1(x)))
        return F.relu(h + (self.down(x) if self.down is not None else x))


class Unet(nn.Module):
    def __init__(self, width, classes, decoder_min):
        super().__init__()
        enc = [ch(n, width) for n in (64, 128, 256, 512)]
        stem = ch(64, width)
        self.stem = ConvBn(1, stem, 7, 2)
        blocks, cin = [], stem
        for i, cout in enumerate(enc):
            blocks += [Basic(cin, cout, 1 if i == 0 else 2), Basic(cout, cout, 1)]
            cin = cout
        self.blocks = nn.ModuleList(blocks)
        skips = [enc[2], enc[1], enc[0], stem, 0]
        ups, cy = [], enc[3]
        for cs, n in zip(skips, (256, 128, 64, 32, 16)):
            cout = max(ch(n, width), decoder_min)
            ups.append(nn.ModuleList([ConvBn(cy + cs, cout, 3), ConvBn(cout, cout, 3)]))
            cy = cout
        self.ups = nn.ModuleList(ups)
        self.head = nn.Conv2d(cy, classes, 3, 1, 1)

    def forward(self, x):
        f1 = F.relu(self.stem(x))
        h = F.max_pool2d(f1, 3, 2, 1)
        feats = []
        for i, b in enumerate(self.blocks):
            h = b(h)
            if i % 2 == 1:
                feats.append(h)
        y = feats.pop()
        skips = list(reversed(feats)) + [f1, None]
        for (c1, c2), s in zip(self.ups, skips):
            y = F.interpolate(y, scale_factor=2, mode="nearest")
            if s is not None:
                y = torch.cat([y, s], 1)
            y = F.relu(c2(F.relu(c1(y))))
        return self.head(y)


def loss_fn(logits, target, classes):
    ce = F.cross_entropy(logits, target)
    one_hot = F.one_hot(target, classes).permute(0, 3, 1, 2).float()
    p = logits.softmax(1)
    inter = (p * one_hot).sum((0, 2, 3))
    card = (p + one_hot).sum((0, 2, 3))
    dice = (2 * inter + 1) / (card + 1)
    present = (one_hot.sum((0, 2, 3)) > 0).float()
    return ce + ((1 - dice) * present).sum() / present.sum().clamp(min=1)


def torch_fps(a):
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    model = Unet(a.width, a.classes, a.decoder_min)
    opt = torch.optim.Adam(model.parameters(), lr=1e-3)
    x = torch.randn(a.batch, 1, a.size, a.size)
    y = torch.randint(0, a.classes, (a.batch, a.size, a.size))
    times = []
    for _ in range(a.steps):
        t0 = time.perf_counter()
        opt.zero_grad()
        loss = loss_fn(model(x), y, a.classes)
        loss.backward()
        opt.step()
        times.append(time.perf_counter() - t0)
    warm = times[2:] or times
    params = sum(p.numel() for p in model.parameters())
    return a.batch * len(warm) / sum(warm), params


def harl_fps(a, scratch, round_):
    out = os.path.join(scratch, f"round{round_}", "unet.onnx")
    cmd = [a.harl_train, "segment", "--data", *a.data, "--out", out, "--width", str(a.width),
           "--decoder-min", str(a.decoder_min), "--batch-size", str(a.batch), "--steps", str(a.steps),
           "--val-frames", "0", "--checkpoint-every", str(a.steps)]
    if a.size != 224:
        cmd += ["--crop", str(a.size)]
    subprocess.run(cmd, check=True, stdout=subprocess.DEVNULL)
    with open(os.path.join(scratch, f"round{round_}", "unet.train", "summary.json")) as f:
        return json.load(f)["frames_per_s"]


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--width", type=float, default=0.25)
    p.add_argument("--decoder-min", type=int, default=16)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--classes", type=int, default=28)
    p.add_argument("--size", type=int, default=224)
    p.add_argument("--harl-train")
    p.add_argument("--data", nargs="*", default=[])
    p.add_argument("--rounds", type=int, default=3)
    a = p.parse_args()
    if not a.harl_train:
        fps, params = torch_fps(a)
        print(f"torch {torch.__version__} width {a.width} batch {a.batch} threads {a.threads}: "
              f"{params} parameters, {fps:.2f} frames/s")
        return
    if not a.data:
        sys.exit("--harl-train needs --data LOG...")
    harl, peer = [], []
    with tempfile.TemporaryDirectory() as scratch:
        for r in range(a.rounds):
            harl.append(harl_fps(a, scratch, r))
            fps, params = torch_fps(a)
            peer.append(fps)
            print(f"round {r + 1}: harl-train {harl[-1]:.2f} frames/s, torch {peer[-1]:.2f} frames/s")
    print(f"width {a.width}, decoder-min {a.decoder_min}, batch {a.batch}, size {a.size}, {a.steps} steps, {a.threads} threads, "
          f"torch {torch.__version__}: best harl-train {max(harl):.2f} frames/s, best torch {max(peer):.2f} "
          f"frames/s, ratio {max(harl) / max(peer):.2f}")


if __name__ == "__main__":
    main()
