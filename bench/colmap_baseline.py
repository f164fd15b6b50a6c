#!/usr/bin/env python3
"""Peer baseline for `sensloc eval`: COLMAP SIFT + mutual nearest-neighbour matching (the hloc
"SIFT + NN" analogue), 2D-3D correspondences through the reference tracks of the source COLMAP
model, and `pycolmap.estimate_and_refine_absolute_pose` (LO-RANSAC + refinement).

For each query of a queries.jsonl (the `sensloc eval` contract):
  1. SIFT on the query (pycolmap.Sift, COLMAP's defaults).
  2. References: those whose camera centre lies within max(20 m, 3 sigma_h) (x-y) of the query's
     GPS, in the model's ENU frame (sensloc's default radius); with --no-prior, all of them.
     Held-out frames (--holdout, default the demo's 03 09 15 21 27) are never references.
  3. Mutual nearest neighbours on L2-normalised SIFT descriptors with Lowe's ratio 0.8.
  4. Only 3-D points seen by at least two references count (as in the sensloc map built with
     the same exclusions). A reference keypoint maps to a 3-D point when a keypoint of the source model with a
     triangulated point lies within 1.5 px of it (the re-extracted SIFT keypoints coincide with
     the model's, which COLMAP's own SIFT produced).
  5. pycolmap.estimate_and_refine_absolute_pose with the query's camera; LOCALIZED when it
     returns a pose with >= 15 inliers (sensloc's minimum).
Reference features are extracted once, before timing (a map-building step). Per-query timing:
extract, match, pose, total (ms). Writes the `sensloc eval --json` schema.

Usage:
  .venv/bin/python bench/colmap_baseline.py --queries maps/lund/queries/queries.jsonl \
      --model data/lund/colmap --images data/lund/images \
      --origin 55.698166666666665,13.195388888888889,37.0 --out baseline.json [--no-prior]
"""
import argparse
import json
import math
import os
import sys
import time
import warnings

import numpy as np
import pycolmap
from PIL import Image
from scipy.spatial import cKDTree

THRESHOLDS = [(0.25, 2.0, "0.25m_2deg"), (0.5, 5.0, "0.5m_5deg"), (1.0, 10.0, "1m_10deg")]
MIN_INLIERS = 15
RATIO = 0.8
TRACK_PX = 1.5


def ecef(lat, lon, alt):
    a, f = 6378137.0, 1 / 298.257223563
    e2 = f * (2 - f)
    la, lo = math.radians(lat), math.radians(lon)
    n = a / math.sqrt(1 - e2 * math.sin(la) ** 2)
    return np.array([(n + alt) * math.cos(la) * math.cos(lo), (n + alt) * math.cos(la) * math.sin(lo), (n * (1 - e2) + alt) * math.sin(la)])


def to_enu(origin, lat, lon, alt):
    la, lo = math.radians(origin[0]), math.radians(origin[1])
    d = ecef(lat, lon, alt) - ecef(*origin)
    r = np.array([[-math.sin(lo), math.cos(lo), 0],
                  [-math.sin(la) * math.cos(lo), -math.sin(la) * math.sin(lo), math.cos(la)],
                  [math.cos(la) * math.cos(lo), math.cos(la) * math.sin(lo), math.sin(la)]])
    return r @ d


def gray(path):
    return np.ascontiguousarray(np.asarray(Image.open(path).convert("L"), dtype=np.uint8))


def sift(extractor, path):
    kp, desc = extractor.extract(gray(path))
    desc = desc.astype(np.float32)
    desc /= np.linalg.norm(desc, axis=1, keepdims=True) + 1e-12
    return kp[:, :2].astype(np.float64), desc


def mutual_nn(dq, dr):
    """Mutual nearest neighbours with the ratio test; returns (query idx, ref idx)."""
    if len(dq) < 2 or len(dr) < 2:
        return np.zeros((0, 2), dtype=int)
    sim = dq @ dr.T
    best = np.argsort(-sim, axis=1)[:, :2]
    d1 = np.sqrt(np.clip(2 - 2 * sim[np.arange(len(dq)), best[:, 0]], 0, None))
    d2 = np.sqrt(np.clip(2 - 2 * sim[np.arange(len(dq)), best[:, 1]], 0, None))
    back = np.argmax(sim, axis=0)
    q = np.arange(len(dq))
    keep = (back[best[:, 0]] == q) & (d1 < RATIO * d2)
    return np.stack([q[keep], best[keep, 0]], axis=1)


def quat_angle_deg(q1, q2):
    d = abs(float(np.dot(q1, q2)))
    return math.degrees(2 * math.acos(min(1.0, d)))


def wxyz_to_rot(q):
    w, x, y, z = q
    return np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                     [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                     [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])


def percentile(v, p):
    v = sorted(x for x in v if math.isfinite(x))
    if not v:
        return 0.0
    x = (len(v) - 1) * p
    lo, hi = math.floor(x), math.ceil(x)
    return v[lo] + (v[hi] - v[lo]) * (x - lo)


def summarize(qs):
    scored = [q for q in qs if q["has_gt"]]
    loc = [q for q in qs if q["status"] == "LOCALIZED" and q["t_err_m"] is not None]

    def within(q, t, r):
        return q["status"] == "LOCALIZED" and q["t_err_m"] is not None and q["t_err_m"] <= t and q["r_err_deg"] <= r

    stages = {}
    for q in qs:
        for k, v in q["timing_ms"].items():
            stages.setdefault(k, []).append(v)
    return {
        "n": len(qs),
        "localized": sum(q["status"] == "LOCALIZED" for q in qs),
        "recall": {k: (100.0 * sum(within(q, t, r) for q in scored) / len(scored) if scored else None) for t, r, k in THRESHOLDS},
        "median_t_err_m": percentile([q["t_err_m"] for q in loc], 0.5) if loc else None,
        "median_r_err_deg": percentile([q["r_err_deg"] for q in loc], 0.5) if loc else None,
        "timing_ms": {k: {"p50": percentile(v, 0.5), "p90": percentile(v, 0.9)} for k, v in stages.items()},
    }


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--queries", default="maps/lund/queries/queries.jsonl")
    ap.add_argument("--model", default="data/lund/colmap")
    ap.add_argument("--images", default="data/lund/images")
    ap.add_argument("--origin", default="55.698166666666665,13.195388888888889,37.0", help="lat,lon,alt of the model's ENU origin")
    ap.add_argument("--holdout", default="03.jpg,09.jpg,15.jpg,21.jpg,27.jpg")
    ap.add_argument("--no-prior", action="store_true", help="match against every reference, not the GPS-gated ones")
    ap.add_argument("--radius", type=float, default=20.0, help="tau_t (m); the gate is max(tau_t, 3 sigma_h)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--out", default="baseline.json")
    a = ap.parse_args()
    origin = [float(x) for x in a.origin.split(",")]
    holdout = set(x for x in a.holdout.split(",") if x)

    rec = pycolmap.Reconstruction(a.model)
    opts = pycolmap.FeatureExtractionOptions()
    opts.num_threads = a.threads
    opts.use_gpu = False
    with warnings.catch_warnings():  # pycolmap 4.2 deprecates Sift for FeatureExtractor; same SIFT
        warnings.simplefilter("ignore", DeprecationWarning)
        extractor = pycolmap.Sift(opts, device=pycolmap.Device.cpu)

    # A 3-D point is usable only when at least two references (not held out) observe it: the
    # points the sensloc map keeps when it is built with the same --exclude list.
    held_ids = {iid for iid, im in rec.images.items() if im.name in holdout}
    usable = {pid for pid, p in rec.points3D.items() if sum(e.image_id not in held_ids for e in p.track.elements) >= 2}
    refs = []
    t0 = time.time()
    for im in rec.images.values():
        if im.name in holdout:
            continue
        kp, desc = sift(extractor, os.path.join(a.images, im.name))
        model_xy = np.array([p.xy for p in im.points2D if p.has_point3D() and p.point3D_id in usable])
        model_id = np.array([p.point3D_id for p in im.points2D if p.has_point3D() and p.point3D_id in usable])
        dist, idx = cKDTree(model_xy).query(kp, distance_upper_bound=TRACK_PX)
        has = np.isfinite(dist)
        p3d = np.full(len(kp), -1, dtype=np.int64)
        p3d[has] = model_id[idx[has]]
        keep = p3d >= 0  # only keypoints with a 3-D point can give a 2D-3D correspondence
        refs.append({"name": im.name, "centre": im.projection_center(), "desc": desc[keep], "p3d": p3d[keep]})
    xyz = {pid: p.xyz for pid, p in rec.points3D.items()}
    print(f"{len(refs)} references ({', '.join(sorted(holdout))} held out), "
          f"{sum(len(r['p3d']) for r in refs)} SIFT keypoints on tracks, {time.time() - t0:.1f} s", file=sys.stderr)

    base = os.path.dirname(os.path.abspath(a.queries))
    queries, errors = [], []
    for n, line in enumerate(open(a.queries), 1):
        if not line.strip():
            continue
        try:
            q = json.loads(line)
            path = os.path.join(base, q["image"])
            if not os.path.isfile(path):
                raise ValueError(f"image {path} does not exist")
            req = q.get("request", {})
            cam = req.get("camera")
            if cam is None:
                raise ValueError("the baseline needs request.camera")
            camera = pycolmap.Camera(model=cam["model"], width=cam["width"], height=cam["height"], params=cam["params"])
            gt = (q.get("gt") or {}).get("cam_from_world")
            if gt is not None and abs(np.linalg.norm(gt["rotation_wxyz"]) - 1) > 1e-3:
                raise ValueError("gt rotation_wxyz is not a unit quaternion")
        except (ValueError, KeyError, TypeError, json.JSONDecodeError) as e:
            errors.append({"line": n, "problem": str(e)})
            print(f"line {n}: {e} (skipped)", file=sys.stderr)
            continue
        timing = {}
        t_start = time.perf_counter()
        t = time.perf_counter()
        kq, dq = sift(extractor, path)
        timing["extract"] = (time.perf_counter() - t) * 1e3
        t = time.perf_counter()
        gps = req.get("gps")
        chosen = refs
        if gps is not None and not a.no_prior:
            p = to_enu(origin, gps["latitude"], gps["longitude"], gps.get("altitude", origin[2]))
            radius = max(a.radius, 3 * (gps.get("horizontal_accuracy_m") or 0))
            chosen = [r for r in refs if np.hypot(*(r["centre"][:2] - p[:2])) <= radius] or refs
        p2, p3 = [], []
        for r in chosen:
            m = mutual_nn(dq, r["desc"])
            for qi, ri in m:
                p2.append(kq[qi])
                p3.append(xyz[int(r["p3d"][ri])])
        timing["match"] = (time.perf_counter() - t) * 1e3
        t = time.perf_counter()
        status, reason, est, inliers = "NOT_LOCALIZED", "TOO_FEW_MATCHES", None, 0
        if len(p2) >= 4:
            res = pycolmap.estimate_and_refine_absolute_pose(np.array(p2), np.array(p3), camera)
            if res is None:
                reason = "POSE_NOT_FOUND"
            else:
                inliers = int(res["num_inliers"])
                if inliers >= MIN_INLIERS:
                    status, reason, est = "LOCALIZED", None, res["cam_from_world"]
                else:
                    reason = "LOW_CONFIDENCE"
        timing["pose"] = (time.perf_counter() - t) * 1e3
        timing["total"] = (time.perf_counter() - t_start) * 1e3
        t_err = r_err = None
        if est is not None and gt is not None:
            R_est = est.rotation.matrix()
            c_est = -R_est.T @ est.translation
            R_gt = wxyz_to_rot(gt["rotation_wxyz"])
            c_gt = -R_gt.T @ np.array(gt["translation"])
            t_err = float(np.linalg.norm(c_est - c_gt))
            xyzw = est.rotation.quat
            r_err = quat_angle_deg(np.array([xyzw[3], xyzw[0], xyzw[1], xyzw[2]]), np.array(gt["rotation_wxyz"]) / np.linalg.norm(gt["rotation_wxyz"]))
        queries.append({"id": q.get("id", str(n)), "condition": q.get("condition", "default"), "status": status, "reason": reason,
                        "t_err_m": t_err, "r_err_deg": r_err, "num_inliers": inliers, "timing_ms": timing, "has_gt": gt is not None})
        print(f"{queries[-1]['id']}: {status} {reason or ''} {len(chosen)} refs, {len(p2)} matches, {inliers} inliers, "
              f"t={t_err if t_err is None else round(t_err, 3)} r={r_err if r_err is None else round(r_err, 2)} {timing['total']:.0f} ms", file=sys.stderr)
    conds = {}
    for q in queries:
        conds.setdefault(q["condition"], []).append(q)
    report = {"conditions": {c: summarize(v) for c, v in sorted(conds.items())}, "queries": queries, "errors": errors}
    with open(a.out, "w") as f:
        json.dump(report, f, indent=2)
    print(f"wrote {a.out}", file=sys.stderr)


if __name__ == "__main__":
    main()
