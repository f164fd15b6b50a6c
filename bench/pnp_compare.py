#!/usr/bin/env python3
"""Side-by-side table of `sensloc bench pnp` against bench_peers.py on the same problems.

Success is recomputed for every method with the issue's criterion (rotation error < 1 deg and
camera-centre error < 0.25 m), from the per-problem errors both tools write.

Usage: pnp_compare.py --peers PEERS.csv --ours SENSLOC.json [--notes TEXT]
"""
import argparse
import csv
import json
import math
import statistics
from collections import defaultdict

ROT_OK, POS_OK = 1.0, 0.25
PEERS = ["poselib_min0", "poselib", "pycolmap", "cv2_usac"]
OURS = ["p3p", "p3p+gravity", "up2p"]


def load(peers_csv, ours_json):
    rows = defaultdict(list)  # (method, N, outl) -> [(ms, rot, pos)]
    with open(peers_csv) as fh:
        for r in csv.DictReader(fh):
            key = (r["method"], int(r["N"]), round(float(r["outlier_ratio"]), 2))
            rows[key].append((float(r["time_ms"]), float(r["rot_err_deg"]), float(r["pos_err_m"])))
    for r in json.load(open(ours_json)):
        rot = r["rot_err_deg"] if r["rot_err_deg"] is not None else math.inf
        pos = r["pos_err_m"] if r["pos_err_m"] is not None else math.inf
        rows[(r["mode"], int(r["N"]), round(float(r["outlier_ratio"]), 2))].append((r["ms"], rot, pos))
    return rows


def summary(v):
    if not v:
        return None
    return {"ms": statistics.median(x[0] for x in v),
            "succ": 100.0 * sum(1 for x in v if x[1] < ROT_OK and x[2] < POS_OK) / len(v),
            "rot": statistics.median(x[1] for x in v), "n": len(v)}


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--peers", required=True)
    ap.add_argument("--ours", required=True)
    ap.add_argument("--notes", default="")
    a = ap.parse_args()
    rows = load(a.peers, a.ours)
    methods = [m for m in PEERS + OURS if any(k[0] == m for k in rows)]
    cells = sorted({(k[1], k[2]) for k in rows})
    S = {(m, c): summary(rows.get((m, *c), [])) for m in methods for c in cells}
    out = ["# PnP benchmark: sensloc vs peers", ""]
    if a.notes:
        out += [a.notes, ""]
    out += [f"Success = rotation error < {ROT_OK} deg and centre error < {POS_OK} m (recomputed for "
            "every method). Threshold 4 px, single thread, median over repeats per problem, "
            "then median over the problems of a cell.", ""]

    def table(title, key, fmt):
        t = [f"## {title}", "", "| N | outl | " + " | ".join(methods) + " |",
             "|---:|---:|" + "---:|" * len(methods)]
        for c in cells:
            vals = [fmt(S[(m, c)][key]) if S[(m, c)] else "-" for m in methods]
            t.append(f"| {c[0]} | {c[1]:.2f} | " + " | ".join(vals) + " |")
        return t + [""]

    out += table("Median time (ms)", "ms", lambda v: f"{v:.3f}")
    out += table("Success (%)", "succ", lambda v: f"{v:.0f}")
    out += table("Median rotation error (deg)", "rot", lambda v: f"{v:.4f}")

    # Ratio table and the targets.
    checks = []
    out += ["## Ratios (peer time / sensloc time; > 1 means sensloc is faster)", "",
            "| N | outl | PoseLib(min0)/up2p | USAC/up2p | up2p rot / PoseLib rot | "
            "p3p/p3p+gravity | PoseLib(min0)/p3p |", "|---:|---:|---:|---:|---:|---:|---:|"]
    for c in cells:
        g = lambda m: S.get((m, c))  # noqa: E731
        pl, cv, up, p3, p3g = g("poselib_min0"), g("cv2_usac"), g("up2p"), g("p3p"), g("p3p+gravity")
        r = lambda x, y: f"{x['ms'] / y['ms']:.2f}" if x and y else "-"  # noqa: E731
        rr = f"{up['rot'] / pl['rot']:.2f}" if up and pl else "-"
        out.append(f"| {c[0]} | {c[1]:.2f} | {r(pl, up)} | {r(cv, up)} | {rr} | {r(p3, p3g)} | {r(pl, p3)} |")
        if c[1] >= 0.75 and up and pl and cv:
            checks.append((f"up2p N={c[0]} o={c[1]:.2f}: >= 5x PoseLib(min0)", pl["ms"] / up["ms"] >= 5.0,
                           f"{pl['ms'] / up['ms']:.1f}x"))
            checks.append((f"up2p N={c[0]} o={c[1]:.2f}: >= 1.5x USAC", cv["ms"] / up["ms"] >= 1.5,
                           f"{cv['ms'] / up['ms']:.2f}x"))
            checks.append((f"up2p N={c[0]} o={c[1]:.2f}: success >= both", up["succ"] >= max(pl["succ"], cv["succ"]),
                           f"{up['succ']:.0f} vs {pl['succ']:.0f}/{cv['succ']:.0f}"))
            checks.append((f"up2p N={c[0]} o={c[1]:.2f}: rot <= 1.1x PoseLib", up["rot"] <= 1.1 * pl["rot"],
                           f"{up['rot'] / pl['rot']:.2f}x"))
        if c[1] >= 0.5 and p3 and p3g:
            checks.append((f"p3p+gravity N={c[0]} o={c[1]:.2f}: faster than p3p, success >= p3p",
                           p3g["ms"] < p3["ms"] and p3g["succ"] >= p3["succ"],
                           f"{p3['ms'] / p3g['ms']:.2f}x, {p3g['succ']:.0f} vs {p3['succ']:.0f}"))
        if p3 and pl:
            checks.append((f"p3p N={c[0]} o={c[1]:.2f}: time <= PoseLib(min0) at equal success",
                           p3["ms"] <= pl["ms"] and p3["succ"] >= pl["succ"],
                           f"{pl['ms'] / p3['ms']:.2f}x, {p3['succ']:.0f} vs {pl['succ']:.0f}"))
    out += ["", "## Must-reach checks", "", "| target | met | value |", "|---|---|---|"]
    out += [f"| {n} | {'yes' if ok else '**no**'} | {v} |" for n, ok, v in checks]
    met = sum(ok for _, ok, _ in checks)
    out += ["", f"{met}/{len(checks)} targets met."]
    print("\n".join(out))


if __name__ == "__main__":
    main()
