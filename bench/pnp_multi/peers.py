#!/usr/bin/env python3
"""PoseLib on the multi-frame problems of gen_multi.py (single-threaded, threshold 4 px).

Methods:
  poselib_gen        poselib.estimate_generalized_absolute_pose on all frames at once
                     (PoseLib's own generalized LO-RANSAC, GP3P + refinement), for reference.
  poselib_perframe   poselib.estimate_absolute_pose on each frame alone; every frame with at
                     least MIN_FRAME_INLIERS inliers gives rig_from_world = cam_from_rig^-1 o
                     cam_from_world; the estimates are averaged: chordal L2 mean of the rotations
                     (SVD projection of their sum), mean of the rig origins in the world. No
                     frame with enough inliers = failure. Time = all frames + the averaging.

RANSAC options: PoseLib's defaults (min_iterations 1000, dyn_num_trials_mult 3, success_prob
0.9999) unless --min-iterations is given (0 = pure adaptive stopping, closer to sensloc's
min_trials 0 / multiplier 1).

Success: rotation error < 1 deg and rig-position error < 0.25 m. A failure counts in the
success rate and as an infinite error in the medians (never skipped).

Usage: python peers.py --problems DIR [--out-csv F] [--out-md F] [--repeats N]
"""
import argparse
import csv
import json
import math
import os
import platform
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")
import numpy as np  # noqa: E402
import poselib  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from gen_multi import load_problem  # noqa: E402

THR = 4.0
RANSAC_OPT = {"max_reproj_error": THR}
MIN_FRAME_INLIERS = 4  # the same rule as `sensloc bench pnp-multi`
SUCCESS_ROT_DEG = 1.0
SUCCESS_POS_M = 0.25
METHODS = ("poselib_gen", "poselib_perframe")


def rot_err_deg(R, Rgt):
    c = (np.trace(R.T @ Rgt) - 1.0) / 2.0
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


def chordal_mean(Rs):
    U, _, Vt = np.linalg.svd(np.sum(Rs, axis=0))
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def prep(a):
    fx, fy, cx, cy = a["camera_params"].tolist()
    w, h = a["image_size"].tolist()
    cam = {"model": "PINHOLE", "width": int(w), "height": int(h), "params": [fx, fy, cx, cy]}
    F = a["points2d"].shape[0]
    ext = []
    for k in range(F):
        p = poselib.CameraPose()
        p.R = a["cam_from_rig_R"][k]
        p.t = a["cam_from_rig_t"][k]
        ext.append(p)
    x = [np.ascontiguousarray(a["points2d"][k]) for k in range(F)]
    X = [np.ascontiguousarray(a["points3d"][k]) for k in range(F)]
    return cam, ext, x, X


def run_gen(a, st):
    cam, ext, x, X = st
    pose, info = poselib.estimate_generalized_absolute_pose(x, X, ext, [cam] * len(x),
                                                            RANSAC_OPT, {})
    ok = int(info["num_inliers"]) > 0
    return ok, pose.R, pose.t.reshape(3)


def run_perframe(a, st):
    cam, ext, x, X = st
    Rs, Cs = [], []
    for k in range(len(x)):
        pose, info = poselib.estimate_absolute_pose(x[k], X[k], cam, RANSAC_OPT, {})
        if int(info["num_inliers"]) < MIN_FRAME_INLIERS:
            continue
        R_cr, t_cr = a["cam_from_rig_R"][k], a["cam_from_rig_t"][k]
        R_rw = R_cr.T @ pose.R
        t_rw = R_cr.T @ (pose.t.reshape(3) - t_cr)
        Rs.append(R_rw)
        Cs.append(-R_rw.T @ t_rw)
    if not Rs:
        return False, None, None
    R = chordal_mean(np.array(Rs))
    C = np.mean(Cs, axis=0)
    return True, R, -R @ C


def evaluate(a, ok, R, t):
    if not ok:
        return math.inf, math.inf
    return rot_err_deg(R, a["R_rig_from_world_gt"]), float(np.linalg.norm(-R.T @ t - a["C_rig_gt"]))


def cpu_name():
    try:
        with open("/proc/cpuinfo") as fh:
            for line in fh:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.machine()


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--problems", required=True)
    ap.add_argument("--out-csv", default="peers_multi.csv")
    ap.add_argument("--out-md", default="peers_multi.md")
    ap.add_argument("--repeats", type=int, default=3, help="timed runs per problem (median)")
    ap.add_argument("--min-iterations", type=int, default=None,
                    help="RANSAC min_iterations (default: PoseLib's, 1000)")
    args = ap.parse_args()
    if args.min_iterations is not None:
        RANSAC_OPT["min_iterations"] = args.min_iterations
    mi = "PoseLib default (1000)" if args.min_iterations is None else args.min_iterations
    with open(os.path.join(args.problems, "manifest.json")) as fh:
        manifest = json.load(fh)
    runs = {"poselib_gen": run_gen, "poselib_perframe": run_perframe}
    rows, warmed = [], False
    for e in manifest["problems"]:
        _, a = load_problem(args.problems, e["name"])
        st = prep(a)
        for m in METHODS:
            if not warmed:
                runs[m](a, st)  # untimed warm-up
            times, res = [], None
            for _ in range(max(1, args.repeats)):
                t0 = time.perf_counter()
                r = runs[m](a, st)
                times.append((time.perf_counter() - t0) * 1e3)
                res = res or r
            rot, pos = evaluate(a, *res)
            rows.append({"name": e["name"], "method": m, "frames": e["frames"], "points": e["points"],
                         "outlier_ratio": e["outlier_ratio"], "ms": float(np.median(times)),
                         "rot_err_deg": rot, "pos_err_m": pos,
                         "success": int(rot < SUCCESS_ROT_DEG and pos < SUCCESS_POS_M)})
        warmed = True
    with open(args.out_csv, "w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    lines = [f"PoseLib {poselib.__version__}, single-threaded, {cpu_name()}, threshold {THR} px, "
             f"min_iterations {mi}, {args.repeats} timed runs per problem (median); success = rot < {SUCCESS_ROT_DEG} deg "
             f"and pos < {SUCCESS_POS_M} m; failures count as infinite errors.", "",
             "| frames | pts/frame | outl | method | #prob | median ms | success % | median rot deg | median pos m |",
             "|---:|---:|---:|---|---:|---:|---:|---:|---:|"]
    cfgs = sorted({(r["frames"], r["points"], r["outlier_ratio"]) for r in rows})
    for (F, P, o) in cfgs:
        for m in METHODS:
            rr = [r for r in rows if (r["frames"], r["points"], r["outlier_ratio"], r["method"]) == (F, P, o, m)]
            lines.append("| {} | {} | {:.2f} | {} | {} | {:.3f} | {:.0f} | {:.4f} | {:.4f} |".format(
                F, P, o, m, len(rr), float(np.median([r["ms"] for r in rr])),
                100 * np.mean([r["success"] for r in rr]),
                float(np.median([r["rot_err_deg"] for r in rr])),
                float(np.median([r["pos_err_m"] for r in rr]))))
    md = "\n".join(lines) + "\n"
    with open(args.out_md, "w") as fh:
        fh.write(md)
    print(md)


if __name__ == "__main__":
    main()
