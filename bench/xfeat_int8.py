#!/usr/bin/env python3
"""Is an int8 XFeat worth it on this CPU? Quantizes models/xfeat/xfeat_dynamic.onnx statically
(QDQ, per-channel int8 weights, uint8 activations; ONNX Runtime's own quantizer) on calibration
frames, then times it against the f32 model at one network size and compares their outputs on
frames the calibration did not see.
  .venv/bin/python bench/xfeat_int8.py [--size 800x600] [--repeats 12] [--threads 2] [--out target/xfeat-int8]
Calibration = the odd lund frames (the development benchmark's calibration half); comparison =
the even ones. Needs the `onnx` package (`bash scripts/setup.sh --dev` installs it)."""
import argparse
import glob
import os
import time

import numpy as np
import onnx
import onnxruntime as ort
from onnx import version_converter
from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
from PIL import Image

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def net_input(path, w, h):
    im = Image.open(path).convert("RGB").resize((w, h), Image.BILINEAR)
    return (np.asarray(im, dtype=np.float32) / 255.0).transpose(2, 0, 1)[None].copy()


class Frames(CalibrationDataReader):
    def __init__(self, xs):
        self.it = iter(xs)

    def get_next(self):
        x = next(self.it, None)
        return None if x is None else {"input": x}


def session(path, threads):
    o = ort.SessionOptions()
    o.intra_op_num_threads = threads
    o.inter_op_num_threads = 1
    o.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
    return ort.InferenceSession(path, o, providers=["CPUExecutionProvider"])


def unit_columns(d):
    d = d[0].reshape(d.shape[1], -1)
    return d / np.maximum(np.linalg.norm(d, axis=0, keepdims=True), 1e-12)


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--size", default="800x600")
    ap.add_argument("--repeats", type=int, default=12)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default=os.path.join(ROOT, "target/xfeat-int8"))
    a = ap.parse_args()
    w, h = map(int, a.size.split("x"))
    os.makedirs(a.out, exist_ok=True)
    frames = sorted(glob.glob(os.path.join(ROOT, "data/lund/images/*.jpg")))
    number = lambda p: int(os.path.splitext(os.path.basename(p))[0])
    calib = [net_input(p, w, h) for p in frames if number(p) % 2 == 1]
    compare = [net_input(p, w, h) for p in frames if number(p) % 2 == 0]

    # Per-channel QDQ needs opset 13; the exported model is opset 12.
    f32 = os.path.join(a.out, "xfeat_f32_opset13.onnx")
    onnx.save(version_converter.convert_version(onnx.load(os.path.join(ROOT, "models/xfeat/xfeat_dynamic.onnx")), 13), f32)
    int8 = os.path.join(a.out, "xfeat_int8.onnx")
    print(f"quantizing on {len(calib)} calibration frames at {w}x{h} ...", flush=True)
    quantize_static(f32, int8, Frames(calib), quant_format=QuantFormat.QDQ, activation_type=QuantType.QUInt8,
                    weight_type=QuantType.QInt8, per_channel=True)

    s = {"f32": session(f32, a.threads), "int8": session(int8, a.threads)}
    x = compare[0]
    for v in s.values():
        v.run(None, {"input": x})
    times = {k: [] for k in s}
    for _ in range(a.repeats):  # interleaved, so that a noisy minute hits both
        for k, v in s.items():
            t = time.perf_counter()
            v.run(None, {"input": x})
            times[k].append(1e3 * (time.perf_counter() - t))
    print(f"\n{w}x{h}, {a.threads} intra-op threads, {a.repeats} interleaved runs, ONNX Runtime {ort.__version__}")
    print("| model | min ms | p50 ms |\n|---|---|---|")
    for k, t in times.items():
        print(f"| {k} | {min(t):.1f} | {np.median(t):.1f} |")

    cos, heat, rel = [], [], []
    for x in compare:
        a32, a8 = s["f32"].run(None, {"input": x}), s["int8"].run(None, {"input": x})
        cos.append(np.sum(unit_columns(a32[0]) * unit_columns(a8[0]), axis=0))
        heat.append(np.mean(np.argmax(a32[1][0], axis=0) == np.argmax(a8[1][0], axis=0)))
        rel.append(np.mean(np.abs(a32[2] - a8[2])) / np.mean(np.abs(a32[2])))
    cos = np.concatenate(cos)
    print(f"\nagreement on the {len(compare)} comparison frames: descriptor cosine median {np.median(cos):.4f}, "
          f"5th percentile {np.percentile(cos, 5):.4f}; keypoint-logit argmax per cell equal {100 * np.mean(heat):.1f} %; "
          f"reliability mean relative difference {100 * np.mean(rel):.1f} %")


if __name__ == "__main__":
    main()
