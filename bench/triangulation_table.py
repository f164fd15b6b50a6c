#!/usr/bin/env python3
"""Table of bench/triangulation.sh: recall per condition and map source, pooled over folds."""
import glob
import json
import os
import re
import statistics
import sys

W = sys.argv[1]
MODES = sys.argv[2:] or ["colmap", "xfeat"]
THRESH = [(0.25, 2.0), (0.5, 5.0), (1.0, 10.0)]


def records(paths):
    out = []
    for p in paths:
        if os.path.exists(p):
            out += json.load(open(p))["queries"]
    return out


def recall_row(recs):
    n = len(recs)
    ok = [r for r in recs if r["status"] == "LOCALIZED" and r.get("t_err_m") is not None]
    rec = [100.0 * sum(1 for r in ok if r["t_err_m"] <= t and r["r_err_deg"] <= a) / max(n, 1) for t, a in THRESH]
    med = statistics.median([r["t_err_m"] for r in ok]) if ok else float("nan")
    inl = statistics.median([r["num_inliers"] for r in ok]) if ok else 0
    return n, len(ok), rec, med, inl


def bundle_stats(d):
    m = json.load(open(os.path.join(d, "manifest.json")))
    size = sum(os.path.getsize(os.path.join(d, f)) for f in m["files"]) + os.path.getsize(os.path.join(d, "manifest.json"))
    kp = os.path.join(d, "keypoints.safetensors")
    return m["num_points"], m["num_observations"], m.get("num_keypoints") or 0, size, (os.path.getsize(kp) if os.path.exists(kp) else 0), m["num_images"]


def refine_row(paths):
    rows = []
    for p in paths:
        if os.path.exists(p):
            for line in open(p):
                if line.startswith("| Descriptor |"):
                    c = [x.strip() for x in line.strip().strip("|").split("|")]
                    rows.append((int(c[1]), float(c[2]), float(c[3].rstrip(" %")), float(c[4].rstrip(" %"))))
    if not rows:
        return "n/a"
    n = sum(r[0] for r in rows)
    w = lambda i: sum(r[0] * r[i] for r in rows) / max(n, 1)
    return f"n {n}, median {w(1):.2f} px, ≤2 px {w(2):.0f} %, ≤4 px {w(3):.0f} %"


folds = sorted(glob.glob(f"{W}/lund-f*"))
scenes = [
    ("lund calibration (odd frames)", [d for d in folds if int(d[-1]) % 2 == 0], True),
    ("lund test (even frames)", [d for d in folds if int(d[-1]) % 2 == 1], True),
    ("herzjesus-p8 test (3 queries)", [W], False),
]
print("| scene | condition | map | n | localized | (25 cm, 2°) | (50 cm, 5°) | (1 m, 10°) | median t err | median inliers |")
print("|---|---|---|---|---|---|---|---|---|---|")
for name, dirs, folds in scenes:
    for cond in ["day", "day-dark"]:
        for mode in MODES:
            paths = [f"{d}/{mode}.json" for d in dirs] if folds else [f"{W}/herzjesus-{mode}.json"]
            recs = [r for r in records(paths) if r["condition"] == cond]
            if not recs:
                continue
            n, loc, rec, med, inl = recall_row(recs)
            print(f"| {name} | {cond} | {mode} | {n} | {loc} | {rec[0]:.0f} % | {rec[1]:.0f} % | {rec[2]:.0f} % | {med * 100:.1f} cm | {inl:.0f} |")
print()
print("| scene | map | points | observations | obs/point | keypoints | bundle bytes | bytes/point (with keypoints) | keypoint file | build s/reference | descriptor refinement (matches within 24 px) |")
print("|---|---|---|---|---|---|---|---|---|---|---|")
for name, dirs, folds in scenes:
    for mode in MODES:
        bdirs = [f"{d}/{mode}" for d in dirs] if folds else [f"{W}/herzjesus-{mode}"]
        bdirs = [b for b in bdirs if os.path.exists(os.path.join(b, "manifest.json"))]
        if not bdirs:
            continue
        st = [bundle_stats(b) for b in bdirs]
        secs = [float(open(b + ".build_s").read()) / s[5] for b, s in zip(bdirs, st)]
        mean = lambda i: sum(s[i] for s in st) / len(st)
        cal = [f"{d}/{mode}.calibrate.txt" for d in dirs] if folds else [f"{W}/herzjesus-{mode}.calibrate.txt"]
        print(f"| {name} | {mode} | {mean(0):.0f} | {mean(1):.0f} | {mean(1) / mean(0):.2f} | {mean(2):.0f} | {mean(3):.0f} | {mean(3) / mean(0):.0f} | {mean(4):.0f} | {statistics.median(secs):.2f} | {refine_row(cal)} |")
