"""Dump real XFeat coarse descriptors for `sensloc bench matching --query-f32/--points-f32`.

A proxy until the map builder exists: the query is one lund image's 80x60 = 4800 cells; the
"points" are the most reliable cells of neighbouring images (single-view cell descriptors, not the
averaged 3D-point descriptors of a real sub-map). Reads data/lund and models/xfeat/xfeat.onnx.

usage: .venv/bin/python scripts/matching_real_descriptors.py OUT_DIR [QUERY_INDEX] [NUM_POINTS]
(NUM_POINTS up to 38,400: the most reliable cells of up to 8 neighbours)
"""
import sys, os
import numpy as np
import cv2
import onnxruntime as ort

root = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
out_dir = sys.argv[1]
qi = int(sys.argv[2]) if len(sys.argv) > 2 else 10
num_points = int(sys.argv[3]) if len(sys.argv) > 3 else 8000
imgs = sorted(os.listdir(os.path.join(root, "data/lund/images")))
sess = ort.InferenceSession(os.path.join(root, "models/xfeat/xfeat.onnx"), providers=["CPUExecutionProvider"])

def dense(name):
    bgr = cv2.imread(os.path.join(root, "data/lund/images", name))
    rgb = cv2.cvtColor(cv2.resize(bgr, (640, 480), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB)
    x = np.zeros((1, 3, 640, 640), np.float32)  # the model is fixed at 640x640: pad below
    x[0, :, :480, :] = rgb.transpose(2, 0, 1) / 255.0
    desc, _, rel = sess.run(None, {"input": x})
    d = desc[0, :, :60, :].transpose(1, 2, 0).reshape(-1, 64)
    d /= np.linalg.norm(d, axis=1, keepdims=True) + 1e-12
    return d.astype(np.float32), rel[0, 0, :60, :].reshape(-1)

q, _ = dense(imgs[qi])
pts, rels = [], []
# Enough neighbours (nearest first) for NUM_POINTS at 4800 cells each, up to 4 on either side.
reach = min(4, max(2, -(-num_points // (2 * 4800))))
for k in [qi + d for r in range(1, reach + 1) for d in (-r, r)]:
    if 0 <= k < len(imgs):
        d, r = dense(imgs[k])
        pts.append(d)
        rels.append(r)
pts, rels = np.concatenate(pts), np.concatenate(rels)
pts = pts[np.argsort(-rels)[:num_points]]
os.makedirs(out_dir, exist_ok=True)
q.astype("<f4").tofile(os.path.join(out_dir, "query.f32"))
pts.astype("<f4").tofile(os.path.join(out_dir, "points.f32"))
print(f"query {imgs[qi]}: {q.shape[0]} cells; points: {pts.shape[0]} from neighbours -> {out_dir}")
