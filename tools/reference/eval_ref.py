#!/usr/bin/python3
"""Independent check of `waffle eval`: the semantic-kitti-api evaluator's arithmetic
(np_ioueval.iouEval: conf[pred, gt], ignored columns zeroed, IoU = tp / (tp + fp + fn + 1e-15),
mean over the non-ignored classes) on real labels and deterministic predictions.

  /usr/bin/python3 tools/reference/eval_ref.py [--data /work/shared/data]

Predictions: for point i with learning id g (1..19) of the ground truth, the prediction is
g when i % 3 != 0, else ((g - 1 + 1 + i % 5) % 19) + 1; learning id 0 stays 0 ("unlabeled").
Written: tests/fixtures/eval/kitti_eval_ref.txt (per-class IoU in the official order, then the
official mIoU over all 19 classes and the mean over the classes present).
"""
import argparse
import os

import numpy as np
import yaml

HERE = os.path.dirname(os.path.abspath(__file__))
REPO = os.path.dirname(os.path.dirname(HERE))
SCANS = ["semantickitti/sequences/00/labels/000000.label", "semantickitti/sequences/00/labels/000001.label",
         "semantickitti/sequences/00/labels/000002.label", "semantickitti/sequences/07/labels/000964.label"]


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--data", default=os.path.join(REPO, "..", "shared", "data"))
    a = ap.parse_args()
    cfg = yaml.safe_load(open(os.path.join(a.data, "semantic-kitti.yaml")))
    lut = np.zeros(max(cfg["learning_map"]) + 1, dtype=np.int64)
    for k, v in cfg["learning_map"].items():
        lut[k] = v
    n = len(cfg["learning_map_inv"])  # 20 with "unlabeled"
    ignore = [c for c, ign in cfg["learning_ignore"].items() if ign]
    conf = np.zeros((n, n), dtype=np.int64)
    for rel in SCANS:
        gt = lut[np.fromfile(os.path.join(a.data, rel), dtype=np.uint32) & 0xFFFF]
        i = np.arange(len(gt))
        shifted = (gt - 1 + 1 + i % 5) % 19 + 1
        pred = np.where((i % 3 == 0) & (gt > 0), shifted, gt)
        np.add.at(conf, (pred, gt), 1)
    conf[:, ignore] = 0
    tp = np.diag(conf).astype(np.float64)
    fp = conf.sum(axis=1) - tp
    fn = conf.sum(axis=0) - tp
    iou = tp / (tp + fp + fn + 1e-15)
    include = [c for c in range(n) if c not in ignore]
    present = [c for c in include if tp[c] + fp[c] + fn[c] > 0]
    out = os.path.join(REPO, "tests", "fixtures", "eval")
    os.makedirs(out, exist_ok=True)
    with open(os.path.join(out, "kitti_eval_ref.txt"), "w") as f:
        f.write("# semantic-kitti-api arithmetic on " + ", ".join(SCANS) + " (tools/reference/eval_ref.py)\n")
        for c in include:
            f.write(f"iou {c - 1} {iou[c]:.17g}\n")
        f.write(f"miou_official {iou[include].mean():.17g}\n")
        f.write(f"miou_present {iou[present].mean():.17g}\n")
    print(f"official mIoU {100 * iou[include].mean():.4f}, present {100 * iou[present].mean():.4f} "
          f"({len(present)} classes)")


if __name__ == "__main__":
    main()
