#!/usr/bin/env python3
"""Before/after picture of `--degrade dark`, `night` and `night-exposed` (docs/eval.md).
  python3 bench/degradation_figure.py [OUT.png]   (after `cargo build --release`; needs pillow)
Writes the demo queries degraded with seed 7 through `sensloc eval --export-degraded`, then puts
day, dark, night and night-exposed side by side for three of them, with a 3× crop of the night
image."""
import json
import os
import subprocess
import sys
import tempfile

from PIL import Image, ImageDraw

OUT = sys.argv[1] if len(sys.argv) > 1 else "docs/degradation-night.png"
BIN = os.environ.get("SENSLOC_BIN", "target/release/sensloc")
tmp = tempfile.mkdtemp()
subprocess.run([BIN, "eval", "--map", "maps/lund", "--degrade", "dark,night,night-exposed", "--seed", "7", "--export-degraded", tmp], check=True, env={**os.environ, "RUST_LOG": "warn"})
queries = [json.loads(l) for l in open("maps/lund/queries/queries.jsonl") if l.strip()]
W, H, PAD, TOP = 320, 240, 6, 22
rows = [0, 2, 4]
sheet = Image.new("RGB", (5 * W + 4 * PAD, len(rows) * (H + PAD) + TOP), "white")
draw = ImageDraw.Draw(sheet)
for c, label in enumerate(["day (the query as shot)", "--degrade dark", "--degrade night", "--degrade night-exposed", "night, 3x crop"]):
    draw.text((c * (W + PAD) + 4, 4), label, fill="black")
for r, i in enumerate(rows):
    day = Image.open(os.path.join("maps/lund/queries", queries[i]["image"])).convert("RGB")
    dark = Image.open(os.path.join(tmp, "dark", f"{i + 1:04d}.png")).convert("RGB")
    night = Image.open(os.path.join(tmp, "night", f"{i + 1:04d}.jpg")).convert("RGB")
    exposed = Image.open(os.path.join(tmp, "night-exposed", f"{i + 1:04d}.jpg")).convert("RGB")
    cw, ch = night.width // 3, night.height // 3
    crop = night.crop((night.width // 3, night.height // 2, night.width // 3 + cw, night.height // 2 + ch))
    for c, im in enumerate([day, dark, night, exposed, crop]):
        sheet.paste(im.resize((W, H), Image.NEAREST if c == 4 else Image.BILINEAR), (c * (W + PAD), TOP + r * (H + PAD)))
sheet.save(OUT)
print(f"wrote {OUT}")
