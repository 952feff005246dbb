#!/usr/bin/env python3
"""How well a trained UNet labels, against the log's own ground truth.

    python3 tools/model_agreement.py --truth GT.mcap --model MODEL.mcap [--truth ... --model ...] [--json FILE]

GT.mcap: `harl label LOG` (ground-truth maps); MODEL.mcap: `harl label LOG --model UNET.onnx
--prefer-model --write-semantic` of the same LOG. Pairs are given in order. With
`--truth-topic /harl/semantic` the truth is another model's labels (GT.mcap labelled with
--write-semantic too): a float32 model against its int8 version. Prints, pooled
over all pairs and per pair:
- per-class IoU of the model's maps (/harl/semantic) against the log's maps
  (/camera/semantic), for pedestrian, road, sidewalk, zebra crossing and vehicle (car,
  truck, bus) and the mean over the classes present in the truth;
- label agreement: share of frames with the same unsafe flag, recall of the ground
  truth's unsafe frames, mean absolute reward difference;
- the pedestrians as the risk tracker sees them (8-connected blobs of at least 12
  pixels, METHOD.md section 4): recall of the truth's blobs (a predicted pedestrian pixel
  on the blob) and precision of the predicted blobs (a true pedestrian pixel on it);
- what the truth's pedestrians allow: the share of their pixels in blobs at most two
  pixels wide and in blobs under 12 pixels, and the IoU a prediction one pixel too wide
  (dilated) or too narrow (eroded) all round would score.
Reads with the public mcap reader; needs mcap, mcap-protobuf-support, numpy and scipy.
"""

import argparse
import json
import sys

import numpy as np
from scipy import ndimage
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

NAMES = {1: "Road", 2: "Sidewalk", 12: "Pedestrian", 14: "Car", 15: "Truck", 16: "Bus", 27: "ZebraCrossing"}
CLASSES = 28


def messages(path, topics):
    factory = DecoderFactory()
    with open(path, "rb") as f:
        for _, channel, message, decoded in make_reader(f, decoder_factories=[factory]).iter_decoded_messages(topics=topics):
            yield channel.topic, message.log_time, decoded


def labels(path):
    return {t: (m.unsafe, m.reward) for _, t, m in messages(path, ["/harl/reward"])}


def maps(path, topic):
    for _, t, m in messages(path, [topic]):
        if m.encoding != "mono8":
            sys.exit(f"{path}: {topic} at log_time {t}: expected mono8, found {m.encoding}")
        yield t, np.frombuffer(m.data, np.uint8).reshape(m.height, m.step)[:, : m.width]


PED, MIN_BLOB = 12, 12
EIGHT = np.ones((3, 3), bool)
BLOB_KEYS = ("truth_blobs", "truth_blobs_found", "predicted_blobs", "predicted_blobs_true",
             "ped_pixels", "thin_pixels", "small_pixels", "dilated_pixels", "eroded_pixels")


def blob_counts(gt, predicted, acc):
    """Adds one frame's blob and boundary counts to `acc`."""
    t, p = gt == PED, predicted == PED
    for mask, other, total, hit in ((t, p, "truth_blobs", "truth_blobs_found"),
                                    (p, t, "predicted_blobs", "predicted_blobs_true")):
        lab, n = ndimage.label(mask, EIGHT)
        if n == 0:
            continue
        sizes = np.bincount(lab.ravel(), minlength=n + 1)
        overlap = np.bincount(lab[other].ravel(), minlength=n + 1)
        big = sizes[1:] >= MIN_BLOB
        acc[total] += int(big.sum())
        acc[hit] += int((big & (overlap[1:] > 0)).sum())
        if mask is t:
            acc["ped_pixels"] += int(mask.sum())
            acc["small_pixels"] += int(sizes[1:][~big].sum())
            for k, sl in enumerate(ndimage.find_objects(lab), start=1):
                if sl[1].stop - sl[1].start <= 2:
                    acc["thin_pixels"] += int(sizes[k])
            acc["dilated_pixels"] += int(ndimage.binary_dilation(mask, EIGHT).sum())
            acc["eroded_pixels"] += int(ndimage.binary_erosion(mask, EIGHT).sum())


def blob_scores(acc):
    n = max(acc["ped_pixels"], 1)
    return {
        "blob_recall": acc["truth_blobs_found"] / acc["truth_blobs"] if acc["truth_blobs"] else None,
        "blob_precision": acc["predicted_blobs_true"] / acc["predicted_blobs"] if acc["predicted_blobs"] else None,
        "truth_blobs": acc["truth_blobs"],
        "predicted_blobs": acc["predicted_blobs"],
        "ped_pixels_in_blobs_at_most_2_wide": acc["thin_pixels"] / n,
        "ped_pixels_in_blobs_under_12": acc["small_pixels"] / n,
        "iou_one_pixel_too_wide": acc["ped_pixels"] / max(acc["dilated_pixels"], 1),
        "iou_one_pixel_too_narrow": acc["eroded_pixels"] / n,
    }


def confusion(truth_log, model_log, acc, truth_topic="/camera/semantic"):
    truth = dict(maps(truth_log, truth_topic))
    c = np.zeros((CLASSES, CLASSES), np.int64)
    frames = 0
    for t, predicted in maps(model_log, "/harl/semantic"):
        gt = truth.get(t)
        if gt is None:
            continue
        if gt.shape != predicted.shape:
            ys = np.arange(predicted.shape[0]) * gt.shape[0] // predicted.shape[0]
            xs = np.arange(predicted.shape[1]) * gt.shape[1] // predicted.shape[1]
            gt = gt[ys][:, xs]
        c += np.bincount(gt.astype(np.int64).ravel() * CLASSES + predicted.ravel(), minlength=CLASSES * CLASSES).reshape(CLASSES, CLASSES)
        blob_counts(gt, predicted, acc)
        frames += 1
    return c, frames


def scores(c):
    tp = np.diag(c).astype(float)
    union = c.sum(0) + c.sum(1) - tp
    present = c.sum(1) > 0
    iou = np.where(union > 0, tp / np.maximum(union, 1), np.nan)
    out = {name: (None if np.isnan(iou[k]) or not present[k] else float(iou[k])) for k, name in NAMES.items()}
    out["mean_present"] = float(np.nanmean(iou[present])) if present.any() else None
    out["pixel_accuracy"] = float(tp.sum() / max(c.sum(), 1))
    # Where the pedestrian's pixels went, and where the predicted ones came from.
    ped = 12
    if c[ped].sum() > 0:
        row, col = c[ped] / c[ped].sum(), c[:, ped] / max(c[:, ped].sum(), 1)
        out["pedestrian_truth_predicted_as"] = {int(k): round(float(row[k]), 3) for k in np.argsort(-row)[:4] if row[k] > 0}
        out["pedestrian_predicted_truth_was"] = {int(k): round(float(col[k]), 3) for k in np.argsort(-col)[:4] if col[k] > 0}
    return out


def agreement(truth_log, model_log):
    a, b = labels(truth_log), labels(model_log)
    common = sorted(set(a) & set(b))
    same = sum(a[t][0] == b[t][0] for t in common)
    unsafe = [t for t in common if a[t][0]]
    found = sum(b[t][0] for t in unsafe)
    diff = sum(abs(a[t][1] - b[t][1]) for t in common)
    return {"frames": len(common), "same_flag": same, "truth_unsafe": len(unsafe), "found_unsafe": found, "reward_abs_diff_sum": diff}


def summarise(agr):
    n = max(agr["frames"], 1)
    return {
        "frames": agr["frames"],
        "unsafe_agreement": agr["same_flag"] / n,
        "unsafe_recall": agr["found_unsafe"] / agr["truth_unsafe"] if agr["truth_unsafe"] else None,
        "mean_abs_reward_diff": agr["reward_abs_diff_sum"] / n,
    }


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--truth", action="append", required=True)
    p.add_argument("--model", action="append", required=True)
    p.add_argument("--json")
    p.add_argument("--truth-topic", default="/camera/semantic",
                   help="the truth logs' maps: /harl/semantic compares two models' labels (float32 against int8)")
    a = p.parse_args()
    if len(a.truth) != len(a.model):
        sys.exit("give as many --model logs as --truth logs")
    total_c = np.zeros((CLASSES, CLASSES), np.int64)
    total = {"frames": 0, "same_flag": 0, "truth_unsafe": 0, "found_unsafe": 0, "reward_abs_diff_sum": 0.0}
    per = []
    total_blobs = dict.fromkeys(BLOB_KEYS, 0)
    for truth, model in zip(a.truth, a.model):
        blobs = dict.fromkeys(BLOB_KEYS, 0)
        c, frames = confusion(truth, model, blobs, a.truth_topic)
        for k in blobs:
            total_blobs[k] += blobs[k]
        agr = agreement(truth, model)
        total_c += c
        for k in total:
            total[k] += agr[k]
        row = {"truth": truth, "model": model, "map_frames": frames, "iou": scores(c),
               "pedestrians": blob_scores(blobs), **summarise(agr)}
        per.append(row)
        print(json.dumps(row))
    pooled = {"iou": scores(total_c), "pedestrians": blob_scores(total_blobs), **summarise(total)}
    print(json.dumps({"pooled": pooled}))
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"pooled": pooled, "logs": per}, f, indent=2)


if __name__ == "__main__":
    main()
