#!/usr/bin/env python3
"""Evidence for the LOCALIZED decision rule: run queries that must localize and queries that
must not (wrong place, wrong scene, mirrored frames, GPS moved along the street) through
`sensloc localize`, and print inliers, predicted accuracy, the true error and the verdict.

    python3 bench/decision_study.py [--bin target/release/sensloc] [--map maps/lund]
"""
import argparse, json, math, os, subprocess, sys, tempfile

ap = argparse.ArgumentParser()
ap.add_argument("--bin", default="target/release/sensloc")
ap.add_argument("--map", default="maps/lund")
a = ap.parse_args()
qdir = os.path.join(a.map, "queries")
queries = [json.loads(l) for l in open(os.path.join(qdir, "queries.jsonl"))]
tmp = tempfile.mkdtemp()


def qmul(q, r):
    w1, x1, y1, z1 = q; w2, x2, y2, z2 = r
    return [w1*w2-x1*x2-y1*y2-z1*z2, w1*x2+x1*w2+y1*z2-z1*y2, w1*y2-x1*z2+y1*w2+z1*x2, w1*z2+x1*y2-y1*x2+z1*w2]


def rot(q, v):
    qi = [q[0], -q[1], -q[2], -q[3]]
    return qmul(qmul(q, [0] + list(v)), qi)[1:]


def centre(p):
    q, t = p["rotation_wxyz"], p["translation"]
    qi = [q[0], -q[1], -q[2], -q[3]]
    return [-c for c in rot(qi, t)]


def errors(est, gt):
    ce, cg = centre(est), centre(gt)
    dt = math.dist(ce, cg)
    q1, q2 = est["rotation_wxyz"], gt["rotation_wxyz"]
    d = abs(sum(x * y for x, y in zip(q1, q2)))
    return dt, math.degrees(2 * math.acos(min(1.0, d)))


def run(image, meta, extra=()):
    mp = os.path.join(tmp, "meta.json")
    json.dump(meta, open(mp, "w"))
    out = subprocess.run([a.bin, "localize", "--map", a.map, image, "--meta", mp, *extra],
                         capture_output=True, text=True, env={**os.environ, "RUST_LOG": "error"})
    if out.returncode != 0:
        return {"status": "ERROR", "reason": out.stderr.strip().splitlines()[-1][:80]}
    return json.loads(out.stdout)


rows = []
for q in queries:
    img = os.path.join(qdir, q["image"])
    gt = q["gt"]["cam_from_world"]
    rows.append(("correct", q["id"], run(img, q["request"]), gt))
    for shift in (60.0, 120.0):
        m = json.loads(json.dumps(q["request"]))
        m["gps"]["latitude"] += shift / 111320.0
        rows.append((f"gps +{shift:.0f} m north", q["id"], run(img, m), gt))
    m = {k: v for k, v in q["request"].items() if k != "camera"}
    # Mirrored frame: the same scene with its geometry inverted; no true pose exists.
    from PIL import Image, ImageOps  # noqa: E402
    mirrored = os.path.join(tmp, "mirror.jpg")
    ImageOps.mirror(Image.open(img)).save(mirrored, quality=95)
    rows.append(("mirrored", q["id"], run(mirrored, q["request"], ["--drop", "gps"]), None))
for name in sorted(os.listdir("data/berlin/images")):
    img = os.path.join("data/berlin/images", name)
    rows.append(("other city (Berlin), map forced", name, run(img, {"map": "lund"}, ["--drop", "gps"]), None))

print("| case | query | status | reason | inliers/matches | pred. horiz. m | true t err m | true R err deg |")
print("|---|---|---|---|---|---|---|---|")
for case, qid, r, gt in rows:
    acc = r.get("accuracy") or {}
    inl = r.get("inliers") or {}
    te = re = "-"
    if gt and r.get("cam_from_world"):
        t, rr = errors(r["cam_from_world"], gt)
        te, re = f"{t:.2f}", f"{rr:.2f}"
    ph = f"{acc['horizontal_m']:.2f}" if acc else "-"
    print(f"| {case} | {qid} | {r.get('status')} | {r.get('reason', '')} | {inl.get('num_inliers', '-')}/{inl.get('num_matches', '-')} | {ph} | {te} | {re} |")
