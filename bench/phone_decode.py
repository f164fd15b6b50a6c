"""Phone-size queries for bench/phone_decode.sh.

    python3 bench/phone_decode.py QUERIES.jsonl OUT_DIR   each query at 4x its size (a 1024 x 768
        frame becomes 4096 x 3072, a 12 MP phone frame; bicubic, JPEG quality 92), its
        intrinsics scaled, into OUT_DIR/queries.jsonl
    python3 bench/phone_decode.py --berlin OUT_DIR        the three real 3264 x 2448 phone photos
        of data/berlin forced onto the demo map, which they do not show (decode timing only)
"""
import json
import os
import sys

from PIL import Image

root = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
src, out = sys.argv[1], sys.argv[2]
os.makedirs(out, exist_ok=True)
lines = []
if src == "--berlin":
    berlin = os.path.join(root, "data", "berlin", "images")
    for n in sorted(os.listdir(berlin)):
        if n.endswith(".jpg"):
            lines.append(json.dumps({"id": f"berlin/{n}", "image": os.path.abspath(os.path.join(berlin, n)), "condition": "day", "request": {"map": "lund"}}))
else:
    for line in open(src):
        q = json.loads(line)
        path = q["image"] if os.path.isabs(q["image"]) else os.path.join(os.path.dirname(src), q["image"])
        img = Image.open(path).convert("RGB")
        big = img.resize((4 * img.width, 4 * img.height), Image.BICUBIC)
        name = os.path.splitext(os.path.basename(path))[0] + ".jpg"
        big.save(os.path.join(out, name), format="JPEG", quality=92)
        cam = q["request"]["camera"]
        cam["width"], cam["height"] = 4 * cam["width"], 4 * cam["height"]
        # f, cx, cy scale with the image (pixel centres at +0.5); the distortion does not.
        cam["params"] = [4 * p for p in cam["params"][:3]] + cam["params"][3:]
        q["image"] = name
        lines.append(json.dumps(q))
open(os.path.join(out, "queries.jsonl"), "w").write("\n".join(lines) + "\n")
print(f"wrote {len(lines)} queries to {out}/queries.jsonl", file=sys.stderr)
