#!/usr/bin/env python3
"""Times the state view's embedding choices on the frames `harl report` would use.

    python3 tools/embedding_speed.py LABELLED.mcap [--sample 1500] [--seed 0]

Draws a uniform sample of the log's camera frames, brings each to 16x16 grey (box
averages, as harl report does), and times PCA (numpy's SVD of the centred matrix) and
UMAP (umap-learn, 2 components, its defaults) on the same matrix, each run twice (the
first UMAP run includes numba's compilation; the second is the steady cost). Needs
numpy, pillow, mcap, mcap-protobuf-support and umap-learn; a measurement tool, not a
test.
"""

import argparse
import io
import random
import time

import numpy as np
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory
from PIL import Image


def frames(path, k, seed):
    rng = random.Random(seed)
    sample, seen = [], 0
    with open(path, "rb") as f:
        for _, _, m, msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                topics=["/camera/image"]):
            seen += 1
            if len(sample) < k:
                sample.append(bytes(msg.data))
            else:
                j = rng.randrange(seen)
                if j < k:
                    sample[j] = bytes(msg.data)
    out = np.empty((len(sample), 256), np.float32)
    for i, data in enumerate(sample):
        g = np.asarray(Image.open(io.BytesIO(data)).convert("L"), np.float32) / 255.0
        h, w = g.shape
        out[i] = [g[by * h // 16:max((by + 1) * h // 16, by * h // 16 + 1),
                    bx * w // 16:max((bx + 1) * w // 16, bx * w // 16 + 1)].mean()
                  for by in range(16) for bx in range(16)]
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("log")
    ap.add_argument("--sample", type=int, default=1500)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    x = frames(a.log, a.sample, a.seed)
    for run in (1, 2):
        t = time.perf_counter()
        c = x - x.mean(axis=0)
        _, s, vt = np.linalg.svd(c, full_matrices=False)
        _ = c @ vt[:2].T
        pca = time.perf_counter() - t
        import umap
        t = time.perf_counter()
        umap.UMAP(n_components=2, random_state=None).fit_transform(x)
        um = time.perf_counter() - t
        print(f"run {run}: {len(x)} frames x 256: PCA {pca * 1e3:.1f} ms, UMAP {um:.2f} s ({um / pca:.0f}x)")


if __name__ == "__main__":
    main()
