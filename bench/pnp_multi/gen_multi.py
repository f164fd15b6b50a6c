#!/usr/bin/env python3
"""Deterministic generator of multi-frame (generalized camera) absolute-pose problems.

A phone walks along a street for 8 frames; its odometry gives every frame's pose in a
gravity-aligned rig frame (`cam_from_rig`, exact here). The unknown is `rig_from_world`:
an upright rotation (yaw about z) with a small tilt (the odometry's gravity error), plus an
offset. A problem with F frames uses the first F frames of the walk.

Writes, for every problem, into OUT_DIR (default ./data/pnp_multi_v1):
    <name>.json  header: metadata + the layout of <name>.bin (array name, dtype, shape,
                 byte offset, nbytes) + readable copies of the small arrays
    <name>.bin   little-endian raw arrays, C (row-major) order, concatenated in the order
                 listed in the header; every array starts at an 8-byte-aligned offset.
                 THE .bin IS AUTHORITATIVE (bit-exact).
and one manifest.json listing all problems (name, frames, points, outlier_ratio, index, seed).

Conventions (those of ../../../shared/bench/pnp/gen_pnp.py, COLMAP / PoseLib):
  * World and rig frames: metric, right-handed, Z UP.
  * Camera frame: x right, y down, z forward.
  * A pose (R, t) "b_from_a" maps a -> b: X_b = R @ X_a + t.
      cam_from_rig[k]   X_cam_k = R_cr[k] @ X_rig + t_cr[k]          (known, exact)
      rig_from_world    X_rig   = R_rw @ X_world + t_rw              (unknown, ground truth)
    so cam_k_from_world = cam_from_rig[k] o rig_from_world.
    C_rig = -R_rw^T t_rw is the rig origin in the world.
  * Pinhole, no distortion, one camera for all frames: u = fx Xc/Zc + cx, v = fy Yc/Zc + cy.

Problem generation (per problem, RNG np.random.default_rng(SeedSequence(
    [MASTER_SEED, F, P, round(outlier_ratio*100), index]))):
  * image 1280 x 960; f ~ U(500, 1500); cx = 640 + U(-8, 8); cy = 480 + U(-8, 8)
  * walk in the rig frame: camera k centre (1.5 k + U(-0.1, 0.1), U(-0.2, 0.2), 1.5 + U(-0.05, 0.05)),
    heading (yaw of the optical axis from rig +x) U(-15, 15) deg, pitch U(-5, 5) deg,
    roll U(-3, 3) deg: R_rig_from_cam = R_level(yaw) @ Rx(pitch) @ Rz(roll) (as gen_pnp.py)
  * rig_from_world: R_rw = R_tilt @ Rz(yaw0), yaw0 ~ U(-pi, pi), R_tilt a rotation of exactly
    TILT_DEG = 0.2 deg about a random horizontal axis; C_rig ~ U([-50,50]^2 x [-0.5,0.5]) m
  * per frame, P points: pixel ~ U(image), depth ~ U(4, 40) m, back-projected (distinct
    world points per frame); observation = exact projection + N(0, 1 px^2) per coordinate
  * per frame, round(outlier_ratio * P) randomly chosen observations get their pixel replaced
    by a uniform random pixel (3D point kept)

Arrays in .bin (dtype, shape):
  camera_params        f8 [4]        fx, fy, cx, cy (PINHOLE)
  image_size           f8 [2]        width, height
  cam_from_rig_R       f8 [F,3,3]    R_cr per frame
  cam_from_rig_t       f8 [F,3]      t_cr per frame
  R_rig_from_world_gt  f8 [3,3]
  t_rig_from_world_gt  f8 [3]
  C_rig_gt             f8 [3]        rig origin in the world
  points2d             f8 [F,P,2]    observed pixels (u, v), frame-major
  points3d             f8 [F,P,3]    world points
  inlier_mask          u1 [F,P]      1 = generated as inlier

Usage:  python gen_multi.py [--out DIR] [--per-config K] [--seed S]
"""
import argparse
import json
import math
import os

import numpy as np

FORMAT_VERSION = "pnp_multi_v1"
MASTER_SEED = 20261221
FRAMES_LIST = (2, 4, 8)
POINTS_LIST = (20, 100)
OUTLIER_LIST = (0.5, 0.8)
WALK_FRAMES = 8
STEP_M = 1.5
WIDTH, HEIGHT = 1280, 960
PIXEL_SIGMA = 1.0
TILT_DEG = 0.2
DEPTH_RANGE = (4.0, 40.0)


def rot_x(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)


def rot_z(a):
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)


def rodrigues(rv):
    th = float(np.linalg.norm(rv))
    if th < 1e-15:
        return np.eye(3)
    k = rv / th
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + math.sin(th) * K + (1 - math.cos(th)) * (K @ K)


def level_world_from_cam(yaw):
    """Camera looking horizontally along (cos yaw, sin yaw, 0), y axis = down."""
    s, c = math.sin(yaw), math.cos(yaw)
    return np.array([[s, 0.0, c], [-c, 0.0, s], [0.0, -1.0, 0.0]], dtype=np.float64)


def make_problem(F, P, outlier_ratio, index, master_seed=MASTER_SEED):
    seed = [master_seed, F, P, int(round(outlier_ratio * 100)), index]
    rng = np.random.default_rng(np.random.SeedSequence(seed))
    f = rng.uniform(500.0, 1500.0)
    cx = WIDTH / 2 + rng.uniform(-8, 8)
    cy = HEIGHT / 2 + rng.uniform(-8, 8)

    # the whole 8-frame walk is drawn, so F frames are a prefix of the same kind of walk
    R_cr, t_cr = [], []
    for k in range(WALK_FRAMES):
        c = np.array([STEP_M * k + rng.uniform(-0.1, 0.1), rng.uniform(-0.2, 0.2),
                      1.5 + rng.uniform(-0.05, 0.05)])
        R_rc = (level_world_from_cam(math.radians(rng.uniform(-15, 15)))
                @ rot_x(math.radians(rng.uniform(-5, 5))) @ rot_z(math.radians(rng.uniform(-3, 3))))
        R_cr.append(R_rc.T)
        t_cr.append(-R_rc.T @ c)
    R_cr, t_cr = np.array(R_cr[:F]), np.array(t_cr[:F])

    yaw0 = rng.uniform(-math.pi, math.pi)
    az = rng.uniform(-math.pi, math.pi)
    R_tilt = rodrigues(math.radians(TILT_DEG) * np.array([math.cos(az), math.sin(az), 0.0]))
    R_rw = R_tilt @ rot_z(yaw0)
    C_rig = np.array([rng.uniform(-50, 50), rng.uniform(-50, 50), rng.uniform(-0.5, 0.5)])
    t_rw = -R_rw @ C_rig

    p2d = np.zeros((F, P, 2))
    p3d = np.zeros((F, P, 3))
    inl = np.ones((F, P), dtype=np.uint8)
    n_out = int(round(outlier_ratio * P))
    for k in range(F):
        uv = np.column_stack([rng.uniform(0, WIDTH, P), rng.uniform(0, HEIGHT, P)])
        depth = rng.uniform(*DEPTH_RANGE, P)
        Xc = np.column_stack([(uv[:, 0] - cx) / f, (uv[:, 1] - cy) / f, np.ones(P)]) * depth[:, None]
        Xr = (Xc - t_cr[k]) @ R_cr[k]          # R_cr^T (Xc - t_cr)
        Xw = (Xr - t_rw) @ R_rw                # R_rw^T (Xr - t_rw)
        Xc2 = (Xw @ R_rw.T + t_rw) @ R_cr[k].T + t_cr[k]
        proj = Xc2[:, :2] / Xc2[:, 2:3] * f + np.array([cx, cy])
        p2d[k] = proj + rng.normal(0.0, PIXEL_SIGMA, (P, 2))
        p3d[k] = Xw
        out_idx = rng.permutation(P)[:n_out]
        p2d[k, out_idx] = np.column_stack([rng.uniform(0, WIDTH, n_out), rng.uniform(0, HEIGHT, n_out)])
        inl[k, out_idx] = 0

    arrays = {
        "camera_params": np.array([f, f, cx, cy]),
        "image_size": np.array([float(WIDTH), float(HEIGHT)]),
        "cam_from_rig_R": R_cr,
        "cam_from_rig_t": t_cr,
        "R_rig_from_world_gt": R_rw,
        "t_rig_from_world_gt": t_rw,
        "C_rig_gt": C_rig,
        "points2d": p2d,
        "points3d": p3d,
        "inlier_mask": inl,
    }
    meta = {
        "format": FORMAT_VERSION,
        "frames": F,
        "points": P,
        "outlier_ratio": outlier_ratio,
        "index": index,
        "seed": seed,
        "num_inliers_gt": int(inl.sum()),
        "camera_model": "PINHOLE",
        "pixel_sigma": PIXEL_SIGMA,
        "tilt_deg": TILT_DEG,
        "yaw_deg": math.degrees(yaw0),
    }
    return arrays, meta


def write_problem(out_dir, name, arrays, meta):
    layout, offset, chunks = [], 0, []
    for key, arr in arrays.items():
        dt = "u1" if arr.dtype == np.uint8 else "<f8"
        b = np.ascontiguousarray(arr, dtype=dt).tobytes(order="C")
        layout.append({"name": key, "dtype": dt, "shape": list(arr.shape), "offset": offset,
                       "nbytes": len(b)})
        pad = (-len(b)) % 8
        chunks += [b, b"\0" * pad]
        offset += len(b) + pad
    with open(os.path.join(out_dir, name + ".bin"), "wb") as fh:
        fh.write(b"".join(chunks))
    header = dict(meta)
    header.update({"bin_file": name + ".bin", "bin_size": offset, "endianness": "little",
                   "order": "C (row-major)", "arrays": layout})
    header["values"] = {k: v.tolist() for k, v in arrays.items()
                        if k not in ("points2d", "points3d", "inlier_mask")}
    with open(os.path.join(out_dir, name + ".json"), "w") as fh:
        json.dump(header, fh, indent=1)


def load_problem(dir_, name):
    """Reads a problem back: (header dict, {array name: ndarray})."""
    with open(os.path.join(dir_, name + ".json")) as fh:
        h = json.load(fh)
    with open(os.path.join(dir_, h["bin_file"]), "rb") as fh:
        buf = fh.read()
    arrays = {a["name"]: np.frombuffer(buf, dtype=a["dtype"], count=int(np.prod(a["shape"])),
                                       offset=a["offset"]).reshape(a["shape"]) for a in h["arrays"]}
    return h, arrays


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default=os.path.join(os.path.dirname(os.path.abspath(__file__)),
                                                  "data", FORMAT_VERSION))
    ap.add_argument("--per-config", type=int, default=10)
    ap.add_argument("--seed", type=int, default=MASTER_SEED)
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    manifest = {"format": FORMAT_VERSION, "master_seed": args.seed, "per_config": args.per_config,
                "frames_list": list(FRAMES_LIST), "points_list": list(POINTS_LIST),
                "outlier_list": list(OUTLIER_LIST), "problems": []}
    for F in FRAMES_LIST:
        for P in POINTS_LIST:
            for r in OUTLIER_LIST:
                for i in range(args.per_config):
                    name = f"multi_F{F}_P{P:03d}_o{int(round(r * 100)):02d}_i{i:02d}"
                    arrays, meta = make_problem(F, P, r, i, args.seed)
                    write_problem(args.out, name, arrays, meta)
                    manifest["problems"].append({"name": name, "frames": F, "points": P,
                                                 "outlier_ratio": r, "index": i, "seed": meta["seed"]})
    with open(os.path.join(args.out, "manifest.json"), "w") as fh:
        json.dump(manifest, fh, indent=1)
    print(f"wrote {len(manifest['problems'])} problems to {args.out}")


if __name__ == "__main__":
    main()
