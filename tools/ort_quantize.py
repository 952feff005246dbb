#!/usr/bin/env python3
"""onnxruntime's own static quantizer beside `harl quantize`: the reference int8 model.

    python3 tools/ort_quantize.py --model UNET.onnx --calibrate LOG... -o UNET.ort-int8.onnx
        [--method minmax|percentile|entropy] [--percentile 99.999] [--frames 256] [--reduce-range]

Takes the same calibration frames as `harl quantize` (the same count, spread the same way
over the logs' camera frames: frame i of N is frame floor(i * total / N)), preprocessed
as harl does (tools/ort_peer.py), and runs onnxruntime.quantization.quantize_static with
the layout harl writes: QDQ, uint8 activations, int8 weights per output channel. Label
with the result (`harl label --model UNET.ort-int8.onnx`) and compare as for harl's own
int8 model (README, "int8 models"). Needs onnxruntime, onnx, mcap, numpy.
"""

import argparse
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from ort_peer import decoded, preprocess  # noqa: E402

from onnxruntime.quantization import (  # noqa: E402
    CalibrationDataReader,
    CalibrationMethod,
    QuantFormat,
    QuantType,
    quantize_static,
)

CAMERA = "/camera/image"


def frames(logs, want):
    total = sum(1 for log in logs for _ in decoded(log, CAMERA))
    want = max(1, min(want, total))
    out, index = [], 0
    for log in logs:
        for _, msg in decoded(log, CAMERA):
            if len(out) < want and index == len(out) * total // want:
                out.append(preprocess(msg))
            index += 1
    return out


class Frames(CalibrationDataReader):
    def __init__(self, inputs, name):
        self.it, self.name = iter(inputs), name

    def get_next(self):
        x = next(self.it, None)
        return None if x is None else {self.name: x}


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--model", required=True)
    p.add_argument("--calibrate", nargs="+", required=True)
    p.add_argument("-o", "--output", required=True)
    p.add_argument("--method", choices=["minmax", "percentile", "entropy"], default="percentile")
    p.add_argument("--percentile", type=float, default=99.999)
    p.add_argument("--frames", type=int, default=256)
    p.add_argument("--reduce-range", action="store_true",
                   help="7-bit weights (onnxruntime's reduce_range), as `harl quantize --weights reduced`")
    a = p.parse_args()
    import onnx

    name = onnx.load(a.model).graph.input[0].name
    inputs = frames(a.calibrate, a.frames)
    method = {"minmax": CalibrationMethod.MinMax, "percentile": CalibrationMethod.Percentile,
              "entropy": CalibrationMethod.Entropy}[a.method]
    extra = {"CalibPercentile": a.percentile} if a.method == "percentile" else {}
    start = time.perf_counter()
    quantize_static(a.model, a.output, Frames(inputs, name), quant_format=QuantFormat.QDQ,
                    per_channel=True, activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                    calibrate_method=method, reduce_range=a.reduce_range, extra_options=extra)
    # onnxruntime keeps the float model's shapes, batch dimension included; harl pins the
    # batch to 1, which a symbolic N in those shapes contradicts: they are dropped.
    m = onnx.load(a.output)
    del m.graph.value_info[:]
    onnx.save(m, a.output)
    print(f"{a.output}: {a.method} on {len(inputs)} frames in {time.perf_counter() - start:.1f} s", file=sys.stderr)


if __name__ == "__main__":
    main()
