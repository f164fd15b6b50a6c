#!/usr/bin/env python3
"""Python onnxruntime reference timing of an XFeat ONNX file, for `sensloc bench features`.

Prints one JSON object per line: {"width","height","batch","threads","ms_per_image"} (median of
--reps timed session runs after one warm-up, on real images resized with OpenCV INTER_AREA).
  .venv/bin/python scripts/bench_xfeat_python.py --model models/xfeat/xfeat.onnx \
      --images data/lund/images --size 640x640 --threads 1,2 --reps 16
"""
import argparse
import glob
import json
import os
import statistics
import time

import numpy as np
import onnxruntime as ort
from PIL import Image


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", required=True)
    ap.add_argument("--images", required=True)
    ap.add_argument("--size", default="640x640")
    ap.add_argument("--threads", default="1,2")
    ap.add_argument("--reps", type=int, default=16)
    a = ap.parse_args()
    w, h = (int(v) for v in a.size.split("x"))
    paths = sorted(glob.glob(os.path.join(a.images, "*.jpg")))
    if not paths:
        raise SystemExit(f"no .jpg in {a.images}")
    xs = []
    for p in paths[: a.reps]:
        # Box filter, as OpenCV's INTER_AREA; the timing is of the network, not the resize.
        rgb = np.asarray(Image.open(p).convert("RGB").resize((w, h), Image.Resampling.BOX))
        xs.append(np.ascontiguousarray(rgb.transpose(2, 0, 1)[None].astype(np.float32) / 255.0))
    for t in (int(v) for v in a.threads.split(",")):
        so = ort.SessionOptions()
        so.intra_op_num_threads = t
        s = ort.InferenceSession(a.model, so, providers=["CPUExecutionProvider"])
        s.run(None, {"input": xs[0]})
        times = []
        for k in range(a.reps):
            t0 = time.perf_counter()
            s.run(None, {"input": xs[k % len(xs)]})
            times.append((time.perf_counter() - t0) * 1e3)
        print(json.dumps({"width": w, "height": h, "batch": 1, "threads": t, "ms_per_image": statistics.median(times),
                          "onnxruntime": ort.__version__}), flush=True)


if __name__ == "__main__":
    main()
