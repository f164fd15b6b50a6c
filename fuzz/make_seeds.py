#!/usr/bin/env python3
"""Writes the seed corpora of the fuzz targets into fuzz/seeds/<target>/ from real files:
the demo map (maps/lund), its query images (downsized, truncated), data/berlin (EXIF), data/lund/colmap,
queries.jsonl, and tiny synthetic COLMAP models and map bundles. Run from the repository root:

    .venv/bin/python fuzz/make_seeds.py [--sensloc target/release/sensloc]

The committed corpora (fuzz/corpus/<target>) are these seeds after fuzzing and `cargo fuzz cmin`.
"""
import argparse
import json
import os
import struct
import subprocess
import tempfile
from pathlib import Path

import cv2
import numpy as np

SEP = b"\n@@sensloc-fuzz-part@@\n"  # harness::PART_SEPARATOR
BOUNDARY = "sensloc-bench-boundary-7c1f"  # harness::MULTIPART_CONTENT_TYPE
ROOT = Path(__file__).resolve().parent.parent
OUT = ROOT / "fuzz" / "seeds"


def put(target, name, data):
    d = OUT / target
    d.mkdir(parents=True, exist_ok=True)
    (d / name).write_bytes(data)


def jpeg_segments(b):
    """(marker, segment bytes) of a JPEG up to SOS."""
    i, out = 2, []
    while i + 4 <= len(b) and b[i] == 0xFF:
        m = b[i + 1]
        n = struct.unpack(">H", b[i + 2:i + 4])[0]
        out.append((m, b[i:i + 2 + n]))
        if m == 0xDA:
            break
        i += 2 + n
    return out


def with_app1(small_jpeg, app1):
    return small_jpeg[:2] + app1 + small_jpeg[2:]


def images():
    queries = sorted((ROOT / "maps/lund/queries").glob("*.jpg"))
    berlin = sorted((ROOT / "data/berlin/images").glob("*.jpg"))
    for q in queries[:3]:
        img = cv2.imread(str(q))
        for w in (48, 96):
            h = w * img.shape[0] // img.shape[1]
            small = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
            ok, enc = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, 60])
            b = enc.tobytes()
            put("image", f"{q.stem}_{w}.jpg", b)
            put("image", f"{q.stem}_{w}_cut.jpg", b[: len(b) * 2 // 3])
        ok, enc = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_PROGRESSIVE, 1])
        put("image", f"{q.stem}_progressive.jpg", enc.tobytes())
    for q in berlin:
        raw = q.read_bytes()
        app1 = [s for m, s in jpeg_segments(raw) if m == 0xE1]
        img = cv2.imdecode(np.frombuffer(raw, np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
        small = cv2.resize(img, (64, 48), interpolation=cv2.INTER_AREA)
        ok, enc = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, 50])
        if app1 and len(app1[0]) < 60000:
            put("image", f"berlin_{q.stem}_exif.jpg", with_app1(enc.tobytes(), app1[0]))
    rng = np.random.default_rng(0)
    grey = (rng.random((20, 24)) * 255).astype(np.uint8)
    put("image", "grey.png", cv2.imencode(".png", grey)[1].tobytes())
    rgb = (rng.random((18, 17, 3)) * 255).astype(np.uint8)
    put("image", "rgb.png", cv2.imencode(".png", rgb)[1].tobytes())
    rgba = (rng.random((16, 16, 4)) * 255).astype(np.uint8)
    put("image", "rgba.png", cv2.imencode(".png", rgba)[1].tobytes())
    deep = (rng.random((16, 20, 3)) * 65535).astype(np.uint16)
    png16 = cv2.imencode(".png", deep)[1].tobytes()
    put("image", "rgb16.png", png16)
    put("image", "rgb16_cut.png", png16[:-20])
    put("image", "tiny.png", cv2.imencode(".png", rgb[:4, :4])[1].tobytes())


def requests():
    lines = (ROOT / "maps/lund/queries/queries.jsonl").read_text().splitlines()
    reqs = [json.loads(l)["request"] for l in lines if l.strip()]
    for i, r in enumerate(reqs):
        put("metadata_json", f"query{i}.json", json.dumps(r).encode())
    put("metadata_json", "empty_object.json", b"{}")
    put("metadata_json", "gps_only.json", json.dumps({"gps": reqs[0]["gps"]}).encode())
    put("metadata_json", "nan_string.json", b'{"heading": {"degrees": "NaN"}}')
    put("metadata_json", "pinhole.json", json.dumps({"camera": {"model": "PINHOLE", "width": 640, "height": 480, "params": [500, 500, 320, 240]}, "capture_time": "2024-05-01T12:00:00Z", "condition": "night"}).encode())
    tiny = cv2.imencode(".png", np.zeros((16, 16), np.uint8))[1].tobytes()
    import base64
    body = dict(reqs[1])
    body["image_base64"] = base64.b64encode(tiny).decode()
    put("metadata_json", "json_body.json", json.dumps(body).encode())
    body["image_base64"] = base64.urlsafe_b64encode(tiny).decode().rstrip("=")
    put("metadata_json", "json_body_urlsafe.json", json.dumps(body).encode())
    return reqs, tiny


# --- minimal protobuf encoder for sensloc.v1.LocalizeRequest --------------------------------
def varint(n):
    n &= (1 << 64) - 1
    out = bytearray()
    while True:
        b = n & 0x7F
        n >>= 7
        if n:
            out.append(b | 0x80)
        else:
            out.append(b)
            return bytes(out)


def fld(num, wire, payload):
    key = varint((num << 3) | wire)
    if wire == 0:
        return key + varint(payload)
    if wire == 1:
        return key + struct.pack("<d", payload)
    return key + varint(len(payload)) + payload


MODELS = {"SIMPLE_PINHOLE": 1, "PINHOLE": 2, "SIMPLE_RADIAL": 3, "RADIAL": 4, "OPENCV": 5}


def proto_request(r, image):
    out = fld(1, 2, image)
    if "map" in r:
        out += fld(2, 2, r["map"].encode())
    if "camera" in r:
        c = r["camera"]
        cam = fld(1, 0, MODELS.get(c["model"], 0)) + fld(2, 0, c["width"]) + fld(3, 0, c["height"])
        cam += fld(4, 2, b"".join(struct.pack("<d", p) for p in c["params"]))
        out += fld(3, 2, cam)
    if "gps" in r:
        g = r["gps"]
        gps = fld(1, 1, g["latitude"]) + fld(2, 1, g["longitude"])
        for i, k in ((3, "altitude"), (4, "horizontal_accuracy_m"), (5, "vertical_accuracy_m")):
            if k in g:
                gps += fld(i, 1, g[k])
        out += fld(4, 2, gps)
    if "heading" in r:
        h = r["heading"]
        hd = fld(1, 1, h["degrees"]) + (fld(2, 1, h["accuracy_deg"]) if "accuracy_deg" in h else b"")
        out += fld(5, 2, hd)
    if "gravity" in r:
        g = r["gravity"]
        gr = fld(1, 1, g["x"]) + fld(2, 1, g["y"]) + fld(3, 1, g["z"])
        if "accuracy_deg" in g:
            gr += fld(4, 1, g["accuracy_deg"])
        out += fld(6, 2, gr)
    if "capture_time" in r:
        out += fld(7, 2, r["capture_time"].encode())
    if "condition" in r:
        out += fld(8, 2, r["condition"].encode())
    return out


def multipart(parts):
    out = b""
    for name, ctype, data in parts:
        out += f"--{BOUNDARY}\r\nContent-Disposition: form-data; name=\"{name}\"\r\nContent-Type: {ctype}\r\n\r\n".encode() + data + b"\r\n"
    return out + f"--{BOUNDARY}--\r\n".encode()


def protos_and_multipart(reqs, tiny):
    jpg = (OUT / "image" / "03_48.jpg").read_bytes()
    for i, r in enumerate(reqs):
        put("proto_request", f"query{i}.pb", proto_request(r, jpg if i == 0 else tiny))
        meta = json.dumps(r).encode()
        put("multipart", f"query{i}.mp", multipart([("image", "image/jpeg", jpg if i == 0 else tiny), ("metadata", "application/json", meta)]))
    put("proto_request", "image_only.pb", proto_request({}, tiny))
    put("proto_request", "bad_model.pb", proto_request({"camera": {"model": "X", "width": 1, "height": 1, "params": []}}, b""))
    put("multipart", "image_only.mp", multipart([("image", "image/png", tiny)]))
    put("multipart", "own_ctype.mp", b"!multipart/form-data; boundary=xyz\n" + multipart([("image", "image/png", tiny)]).replace(BOUNDARY.encode(), b"xyz"))
    put("multipart", "twice.mp", multipart([("image", "image/png", tiny), ("image", "image/png", tiny)]))


# --- COLMAP -----------------------------------------------------------------------------------
def colmap_model():
    """A tiny consistent model: 2 cameras, 3 images, 4 points."""
    cams = [(1, 2, 640, 480, [500.0, 505.0, 320.0, 240.0]), (2, 3, 320, 240, [300.0, 160.0, 120.0, 0.01])]
    # image id, q, t, camera, name, points2d [(x, y, pid)]
    q = [0.7071067811865476, 0.0, 0.7071067811865476, 0.0]
    imgs = [
        (1, [1.0, 0, 0, 0], [0.0, 0.0, 0.0], 1, "a.jpg", [(10.5, 20.5, 1), (30.0, 40.0, 2), (5.0, 5.0, -1)]),
        (2, q, [1.0, 2.0, 3.0], 2, "sub dir/b.jpg", [(1.0, 2.0, 1), (3.0, 4.0, 3)]),
        (3, [1.0, 0, 0, 0], [0.5, 0.0, 0.0], 1, "c.jpg", []),
    ]
    pts = [
        (1, [1.0, 2.0, 3.0], [255, 0, 10], 0.5, [(1, 0), (2, 0)]),
        (2, [0.0, -1.0, 5.0], [1, 2, 3], 0.25, [(1, 1)]),
        (3, [4.0, 4.0, 4.0], [9, 9, 9], 1.0, [(2, 1)]),
        (4, [0.0, 0.0, 9.0], [0, 0, 0], 0.0, []),
    ]
    return cams, imgs, pts


def colmap_bin(cams, imgs, pts):
    c = struct.pack("<Q", len(cams)) + b"".join(struct.pack("<IiQQ", i, m, w, h) + struct.pack(f"<{len(p)}d", *p) for i, m, w, h, p in cams)
    im = struct.pack("<Q", len(imgs))
    for i, qv, t, cam, name, p2 in imgs:
        im += struct.pack("<I4d3dI", i, *qv, *t, cam) + name.encode() + b"\0" + struct.pack("<Q", len(p2))
        im += b"".join(struct.pack("<ddQ", x, y, pid if pid >= 0 else (1 << 64) - 1) for x, y, pid in p2)
    p = struct.pack("<Q", len(pts))
    for i, xyz, rgb, err, tr in pts:
        p += struct.pack("<Q3d3Bd", i, *xyz, *rgb, err) + struct.pack("<Q", len(tr)) + b"".join(struct.pack("<II", a, b) for a, b in tr)
    return c, im, p


def colmap_txt(cams, imgs, pts):
    names = {1: "SIMPLE_PINHOLE", 0: "SIMPLE_PINHOLE", 2: "PINHOLE", 3: "SIMPLE_RADIAL", 4: "RADIAL", 5: "OPENCV"}
    c = "# Camera list\n" + "".join(f"{i} {names[m]} {w} {h} {' '.join(map(repr, p))}\n" for i, m, w, h, p in cams)
    im = "# Image list\n"
    for i, qv, t, cam, name, p2 in imgs:
        im += f"{i} {' '.join(map(repr, qv))} {' '.join(map(repr, t))} {cam} {name}\n"
        im += " ".join(f"{x} {y} {pid}" for x, y, pid in p2) + "\n"
    p = "# 3D point list\n" + "".join(f"{i} {' '.join(map(repr, xyz))} {' '.join(map(str, rgb))} {err} {' '.join(f'{a} {b}' for a, b in tr)}\n" for i, xyz, rgb, err, tr in pts)
    return c.encode(), im.encode(), p.encode()


def colmap_seeds():
    cams, imgs, pts = colmap_model()
    bins = colmap_bin(cams, imgs, pts)
    txts = colmap_txt(cams, imgs, pts)
    for k, (b, t) in enumerate(zip(bins, txts)):
        put("colmap", f"bin_{k}", bytes([k]) + b)
        put("colmap", f"txt_{k}", bytes([3 + k]) + t)
    put("colmap", "bin_model", bytes([6]) + SEP.join(bins))
    put("colmap", "txt_model", bytes([7]) + SEP.join(txts))
    real = ROOT / "data/lund/colmap"
    put("colmap", "lund_cameras_bin", bytes([0]) + (real / "cameras.bin").read_bytes())
    # The first image record of the real images.bin, with the count set to 1.
    raw = (real / "images.bin").read_bytes()
    i = 8 + 64
    i = raw.index(b"\0", i) + 1
    n2 = struct.unpack("<Q", raw[i:i + 8])[0]
    first = raw[8:i + 8 + min(n2, 40) * 24]
    first = first[: i - 8] + struct.pack("<Q", min(n2, 40)) + first[i - 8 + 8:]
    put("colmap", "lund_image0_bin", bytes([1]) + struct.pack("<Q", 1) + first)


def bundle_seeds(sensloc):
    with tempfile.TemporaryDirectory() as tmp:
        for k, (pts, ims, trk, vk, seed) in enumerate([(6, 2, 2, 1, 0), (12, 3, 2, 2, 1), (4, 1, 1, 1, 2)]):
            d = Path(tmp) / f"b{k}"
            subprocess.run([sensloc, "map", "synth", "--out", str(d), "--points", str(pts), "--images", str(ims), "--track-len", str(trk), "--vlad-k", str(vk), "--seed", str(seed)], check=True, capture_output=True)
            files = [(d / f).read_bytes() for f in ("manifest.json", "images.json", "images.safetensors", "points.safetensors", "global.safetensors")]
            put("bundle", f"synth{k}", bytes([k % 2]) + SEP.join(files))
    lund = ROOT / "maps/lund"
    put("bundle", "lund_manifest_only", b"\0" + (lund / "manifest.json").read_bytes() + SEP + (lund / "images.json").read_bytes())


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--sensloc", default=str(ROOT / "target/release/sensloc"), help="a built sensloc binary (for `map synth`)")
    a = ap.parse_args()
    images()
    reqs, tiny = requests()
    protos_and_multipart(reqs, tiny)
    colmap_seeds()
    bundle_seeds(a.sensloc)
    for t in sorted(os.listdir(OUT)):
        files = list((OUT / t).iterdir())
        print(f"{t}: {len(files)} seeds, {sum(f.stat().st_size for f in files)} bytes")


if __name__ == "__main__":
    main()
