#!/usr/bin/env python3
"""Builds the ResNet18-UNet harl segments frames with, as ONNX, with seeded weights.

    python3 tools/make_unet.py OUT.onnx [--width 1.0] [--classes 28] [--size 224] [--seed 0]

Encoder: ResNet18 (7x7 stem, max pool, four stages of two basic blocks, 64-128-256-512
channels; batch norm folded into the convolutions), one input channel (grey).
Decoder: UNet with skip connections, five blocks of nearest x2 upsampling, concatenation
with the encoder feature of the same size, and two 3x3 convolutions with ReLU
(256-128-64-32-16 channels), then a 3x3 convolution to the class logits.

Input `image` [N, 1, size, size] float32, output `logits` [N, classes, size, size]; the
batch dimension is dynamic. `--width` scales every channel count: 1.0 is the paper's
size (about 14.3 M parameters), 0.0625 the tiny fixture model. Weights are He-normal
from `--seed`, so the same arguments give the same file. Needs only `onnx` and `numpy`.
"""

import argparse
import sys

import numpy as np
import onnx
from onnx import TensorProto, helper, numpy_helper


class Graph:
    def __init__(self, seed):
        self.rng = np.random.default_rng(seed)
        self.nodes = []
        self.inits = []
        self.count = 0
        self.params = 0

    def name(self, kind):
        self.count += 1
        return f"{kind}_{self.count}"

    def conv(self, x, cin, cout, k, stride=1, relu=True):
        w = self.rng.normal(0.0, np.sqrt(2.0 / (cin * k * k)), size=(cout, cin, k, k)).astype(np.float32)
        b = self.rng.normal(0.0, 0.01, size=(cout,)).astype(np.float32)
        wn, bn, out = self.name("w"), self.name("b"), self.name("conv")
        self.inits += [numpy_helper.from_array(w, wn), numpy_helper.from_array(b, bn)]
        self.params += w.size + b.size
        pad = k // 2
        self.nodes.append(
            helper.make_node(
                "Conv", [x, wn, bn], [out], kernel_shape=[k, k], strides=[stride, stride], pads=[pad] * 4
            )
        )
        return self.relu(out) if relu else out

    def relu(self, x):
        out = self.name("relu")
        self.nodes.append(helper.make_node("Relu", [x], [out]))
        return out

    def add(self, a, b):
        out = self.name("add")
        self.nodes.append(helper.make_node("Add", [a, b], [out]))
        return out

    def maxpool(self, x):
        out = self.name("pool")
        self.nodes.append(helper.make_node("MaxPool", [x], [out], kernel_shape=[3, 3], strides=[2, 2], pads=[1] * 4))
        return out

    def upsample(self, x):
        scales = self.name("scales")
        self.inits.append(numpy_helper.from_array(np.array([1, 1, 2, 2], dtype=np.float32), scales))
        out = self.name("up")
        self.nodes.append(helper.make_node("Resize", [x, "", scales], [out], mode="nearest"))
        return out

    def concat(self, a, b):
        out = self.name("cat")
        self.nodes.append(helper.make_node("Concat", [a, b], [out], axis=1))
        return out

    def basic_block(self, x, cin, cout, stride):
        y = self.conv(x, cin, cout, 3, stride)
        y = self.conv(y, cout, cout, 3, 1, relu=False)
        short = x if (stride == 1 and cin == cout) else self.conv(x, cin, cout, 1, stride, relu=False)
        return self.relu(self.add(y, short))


def build(width, classes, size, seed, channels=1):
    c = lambda n: max(1, int(round(n * width)))  # noqa: E731
    g = Graph(seed)
    x = "image"
    f1 = g.conv(x, channels, c(64), 7, 2)  # size/2
    y = g.maxpool(f1)  # size/4
    stages = []
    cin = c(64)
    for i, cout in enumerate([c(64), c(128), c(256), c(512)]):
        y = g.basic_block(y, cin, cout, 1 if i == 0 else 2)
        y = g.basic_block(y, cout, cout, 1)
        stages.append((y, cout))
        cin = cout
    (f2, c2), (f3, c3), (f4, c4), (f5, c5) = stages
    skips = [(f4, c4), (f3, c3), (f2, c2), (f1, c(64)), (None, 0)]
    y, cy = f5, c5
    for (skip, cs), cout in zip(skips, [c(256), c(128), c(64), c(32), c(16)]):
        y = g.upsample(y)
        if skip is not None:
            y = g.concat(y, skip)
        y = g.conv(y, cy + cs, cout, 3)
        y = g.conv(y, cout, cout, 3)
        cy = cout
    logits = g.conv(y, cy, classes, 3, relu=False)
    g.nodes.append(helper.make_node("Identity", [logits], ["logits"]))
    graph = helper.make_graph(
        g.nodes,
        "resnet18_unet",
        [helper.make_tensor_value_info("image", TensorProto.FLOAT, ["N", channels, size, size])],
        [helper.make_tensor_value_info("logits", TensorProto.FLOAT, ["N", classes, size, size])],
        g.inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)], producer_name="harl tools/make_unet.py")
    model.ir_version = 8
    onnx.checker.check_model(model)
    return model, g.params


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out")
    p.add_argument("--width", type=float, default=1.0)
    p.add_argument("--classes", type=int, default=28)
    p.add_argument("--size", type=int, default=224)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--channels", type=int, default=1, help="input channels (harl expects 1; others make bad-model fixtures)")
    a = p.parse_args()
    if a.size % 32:
        sys.exit("--size must be a multiple of 32")
    model, params = build(a.width, a.classes, a.size, a.seed, a.channels)
    onnx.save(model, a.out)
    print(f"{a.out}: ResNet18-UNet width {a.width}, {params:,} parameters, {a.classes} classes, {a.size}x{a.size}")


if __name__ == "__main__":
    main()
