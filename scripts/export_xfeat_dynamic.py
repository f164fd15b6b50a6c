#!/usr/bin/env python3
"""Rebuild the provided XFeat ONNX export (fixed 1x3x640x640) with dynamic batch, height and width.

The provided graph hard-codes its input size in three places:
  * the 8x8 `unfold` feeding the keypoint head was traced into 160 Slice/Transpose/Unsqueeze nodes
    and two Reshapes with constant shapes; for a 1-channel input it is exactly SpaceToDepth(8)
    (output channel = ky*8 + kx), so the whole chain becomes one node;
  * the two bilinear Resizes (x4, x5 -> x3 size) use the constant sizes [80, 80]; they now read the
    size of x3 at run time (Shape -> Slice[2:4]).
Everything else (weights, op attributes, opset 12) is copied unchanged, except one exact
reparametrisation for CPU speed ("s2d stem", --no-s2d-stem to skip): the first two convolutions
(1->4 channels 3x3 stride 1 at full resolution, ReLU, 4->8 3x3 stride 2) are rewritten on
SpaceToDepth(2) of the input: 4->16 channels 3x3 at half resolution (the 4 output phases of each
2x2 block as channels), ReLU, then 16->8 2x2 with padding (1,1,0,0). Same arithmetic, but no
full-resolution 4-channel tensor (ONNX Runtime pads it to 16 channels in its blocked layout: 4x
the memory traffic, which made large batches slower per image than batch 1).

Usage:
  .venv/bin/python scripts/export_xfeat_dynamic.py [--src models/xfeat/xfeat.onnx]
      [--dst models/xfeat/xfeat_dynamic.onnx] [--images data/lund/images] [--check-only]
It writes the model, then proves max|d| <= 1e-4 against the original at 640x640 on real images,
and that a batch of 4 equals 4 single runs at 640x480.
"""
import argparse
import glob
import hashlib
import os
import sys

import numpy as np
import onnx
from onnx import helper, TensorProto

UNFOLD_IN = "126"      # InstanceNorm output, [B,1,H,W]
UNFOLD_OUT = "1250"    # unfold result, [B,64,H/8,W/8]
X3 = "176"             # 1/8-scale feature map whose H,W the Resizes target
FIXED_SIZES = ("1339", "1343")
OUTPUTS = {"output": ("N", 64, "H8", "W8"), "1266": ("N", 65, "H8", "W8"), "266": ("N", 1, "H8", "W8")}


def s2d_stem(nodes, inits, x="126", conv1_out="1267", relu_out="131", conv2_out="1270"):
    """Rewrites Conv(x)->Relu->Conv(stride 2) on SpaceToDepth(x, 2); returns the new node list and
    initializers to add. See the module docstring."""
    from onnx import numpy_helper
    byout = {n.output[0]: n for n in nodes}
    c1, r1, c2 = byout[conv1_out], byout[relu_out], byout[conv2_out]
    attrs = lambda n: {a.name: helper.get_attribute_value(a) for a in n.attribute}
    assert c1.input[0] == x and r1.input[0] == conv1_out and c2.input[0] == relu_out
    assert attrs(c1)["pads"] == [1, 1, 1, 1] and attrs(c1)["strides"] == [1, 1]
    assert attrs(c2)["pads"] == [1, 1, 1, 1] and attrs(c2)["strides"] == [2, 2]
    w1 = numpy_helper.to_array(inits[c1.input[1]]); b1 = numpy_helper.to_array(inits[c1.input[2]])
    w2 = numpy_helper.to_array(inits[c2.input[1]]); b2 = numpy_helper.to_array(inits[c2.input[2]])
    c_mid, c_in = w1.shape[0], w1.shape[1]
    assert c_in == 1 and w1.shape[2:] == (3, 3) and w2.shape[1] == c_mid
    # Stem conv: output channel (py*2+px)*c_mid + c at half-res (I, J) is full-res pixel
    # (2I+py, 2J+px); full-res tap offset a in {-1,0,1} reads s2d block I + floor((py+a)/2),
    # phase (py+a) mod 2.
    k1 = np.zeros((4 * c_mid, 4, 3, 3), np.float32)
    for py in range(2):
        for px in range(2):
            for a in (-1, 0, 1):
                for b in (-1, 0, 1):
                    ky, dy = (py + a) // 2 + 1, (py + a) % 2
                    kx, dx = (px + b) // 2 + 1, (px + b) % 2
                    for c in range(c_mid):
                        k1[(py * 2 + px) * c_mid + c, dy * 2 + dx, ky, kx] += w1[c, 0, a + 1, b + 1]
    kb1 = np.tile(b1, 4).astype(np.float32)
    # Stride-2 conv: tap offset a reads block I + floor(a/2) (0 or -1), phase a mod 2.
    k2 = np.zeros((w2.shape[0], 4 * c_mid, 2, 2), np.float32)
    for a in (-1, 0, 1):
        for b in (-1, 0, 1):
            ky, py = a // 2 + 1, a % 2
            kx, px = b // 2 + 1, b % 2
            for c in range(c_mid):
                k2[:, (py * 2 + px) * c_mid + c, ky, kx] += w2[:, c, a + 1, b + 1]
    new_inits = [numpy_helper.from_array(k1, "stem_s2d_w1"), numpy_helper.from_array(kb1, "stem_s2d_b1"),
                 numpy_helper.from_array(k2, "stem_s2d_w2"), numpy_helper.from_array(b2.astype(np.float32), "stem_s2d_b2")]
    repl = {
        id(c1): [helper.make_node("SpaceToDepth", [x], ["stem_s2d_x"], blocksize=2, name="stem_s2d"),
                 helper.make_node("Conv", ["stem_s2d_x", "stem_s2d_w1", "stem_s2d_b1"], ["stem_s2d_c1"], kernel_shape=[3, 3], pads=[1, 1, 1, 1], strides=[1, 1], name="stem_s2d_conv1")],
        id(r1): [helper.make_node("Relu", ["stem_s2d_c1"], ["stem_s2d_r1"], name="stem_s2d_relu1")],
        id(c2): [helper.make_node("Conv", ["stem_s2d_r1", "stem_s2d_w2", "stem_s2d_b2"], [conv2_out], kernel_shape=[2, 2], pads=[1, 1, 0, 0], strides=[1, 1], name="stem_s2d_conv2")],
    }
    out = []
    for n in nodes:
        out.extend(repl.get(id(n), [n]))
    return out, new_inits


def rebuild(src_path, stem=True):
    m = onnx.load(src_path)
    g = m.graph
    producers = {o: n for n in g.node for o in n.output}
    assert UNFOLD_OUT in producers and X3 in producers, "unexpected source graph"
    inits = {i.name: i for i in g.initializer}

    new_nodes = [
        helper.make_node("SpaceToDepth", [UNFOLD_IN], [UNFOLD_OUT], blocksize=8, name="unfold8_s2d"),
        helper.make_node("Shape", [X3], ["x3_shape"], name="x3_shape"),
        helper.make_node("Constant", [], ["c2"], value=helper.make_tensor("c2", TensorProto.INT64, [1], [2])),
        helper.make_node("Constant", [], ["c4"], value=helper.make_tensor("c4", TensorProto.INT64, [1], [4])),
        helper.make_node("Slice", ["x3_shape", "c2", "c4"], ["x3_hw"], name="x3_hw"),
    ]
    # Keep only the nodes the outputs still need once UNFOLD_OUT comes from SpaceToDepth.
    needed, keep, stack = set(), set(), list(OUTPUTS)
    while stack:
        t = stack.pop()
        if t in needed:
            continue
        needed.add(t)
        if t == UNFOLD_OUT or t in ("x3_hw",):
            stack.append(UNFOLD_IN if t == UNFOLD_OUT else X3)
            continue
        n = producers.get(t)
        if n is None:
            continue
        keep.add(id(n))
        for i in n.input:
            stack.append("x3_hw" if i in FIXED_SIZES else i)
    kept = []
    for n in g.node:
        if id(n) not in keep or n.output[0] == UNFOLD_OUT:
            continue
        for k, i in enumerate(n.input):
            if i in FIXED_SIZES:
                n.input[k] = "x3_hw"
        kept.append(n)
    # Insert the new nodes right after their inputs exist (topological: after X3's producer).
    x3_idx = next(k for k, n in enumerate(kept) if X3 in n.output)
    nodes = kept[: x3_idx + 1] + new_nodes + kept[x3_idx + 1:]
    extra = []
    if stem:
        nodes, extra = s2d_stem(nodes, inits)
    used = {i for n in nodes for i in n.input}
    initializers = [i for i in g.initializer if i.name in used] + extra

    inp = helper.make_tensor_value_info("input", TensorProto.FLOAT, ["N", 3, "H", "W"])
    outs = [helper.make_tensor_value_info(k, TensorProto.FLOAT, list(v)) for k, v in OUTPUTS.items()]
    graph = helper.make_graph(nodes, "xfeat_dynamic", [inp], outs, initializers)
    model = helper.make_model(graph, opset_imports=list(m.opset_import), producer_name="sensloc export_xfeat_dynamic.py")
    model.ir_version = m.ir_version
    model.doc_string = "XFeat (verlab/accelerated_features, Apache-2.0) with dynamic batch/H/W; see models/xfeat/README.md"
    onnx.checker.check_model(model)
    return model, len(g.node), len(nodes)


def load_images(folder, w, h, n):
    import cv2
    paths = sorted(glob.glob(os.path.join(folder, "*.jpg")))[:n]
    if not paths:
        sys.exit(f"no .jpg images in {folder}")
    out = []
    for p in paths:
        bgr = cv2.imread(p, cv2.IMREAD_COLOR)
        rgb = cv2.cvtColor(cv2.resize(bgr, (w, h), interpolation=cv2.INTER_AREA), cv2.COLOR_BGR2RGB)
        out.append(rgb.transpose(2, 0, 1).astype(np.float32) / 255.0)
    return out


def check(src, dst, images):
    import onnxruntime as ort
    so = ort.SessionOptions()
    so.intra_op_num_threads = 2
    a = ort.InferenceSession(src, so, providers=["CPUExecutionProvider"])
    b = ort.InferenceSession(dst, so, providers=["CPUExecutionProvider"])
    names = list(OUTPUTS)
    worst = 0.0
    imgs = load_images(images, 640, 640, 4)
    for x in imgs:
        ra = a.run(names, {"input": x[None]})
        rb = b.run(names, {"input": x[None]})
        for name, u, v in zip(names, ra, rb):
            assert u.shape == v.shape, (name, u.shape, v.shape)
            worst = max(worst, float(np.abs(u - v).max()))
    print(f"640x640, {len(imgs)} lund images: max|d| dynamic vs original = {worst:.3g}")
    ok = worst <= 1e-4
    # Batch consistency at another size (the original cannot run it).
    imgs = load_images(images, 640, 480, 4)
    batched = b.run(names, {"input": np.stack(imgs)})
    bworst = 0.0
    for k, x in enumerate(imgs):
        single = b.run(names, {"input": x[None]})
        for u, v in zip(single, batched):
            bworst = max(bworst, float(np.abs(u[0] - v[k]).max()))
    print(f"640x480, batch 4 vs 4 single runs: max|d| = {bworst:.3g}; shapes {[t.shape for t in batched]}")
    ok = ok and bworst <= 1e-4
    return ok


def main():
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    ap = argparse.ArgumentParser()
    ap.add_argument("--src", default=os.path.join(root, "models/xfeat/xfeat.onnx"))
    ap.add_argument("--dst", default=os.path.join(root, "models/xfeat/xfeat_dynamic.onnx"))
    ap.add_argument("--images", default=os.path.join(root, "data/lund/images"))
    ap.add_argument("--check-only", action="store_true")
    ap.add_argument("--no-s2d-stem", action="store_true", help="keep the original first two convolutions")
    args = ap.parse_args()
    if not args.check_only:
        model, n_before, n_after = rebuild(args.src, stem=not args.no_s2d_stem)
        onnx.save(model, args.dst)
        print(f"wrote {args.dst}: {n_before} -> {n_after} nodes")
    with open(args.dst, "rb") as f:
        print("sha256", hashlib.sha256(f.read()).hexdigest())
    if not check(args.src, args.dst, args.images):
        sys.exit("equivalence check FAILED")
    print("equivalence check passed (<= 1e-4)")


if __name__ == "__main__":
    main()
