#!/usr/bin/env python3
"""Tables of bench/devset.sh from its per-query records (`sensloc eval --json`).

Splits: CALIBRATION = lund folds 0, 2, 4 (odd frames); TEST = lund folds 1, 3, 5 (even frames),
and herzjesus-p8 (test only, shown apart). Every default is chosen on CALIBRATION; figures are
reported on TEST.
  python3 bench/devset_table.py WORK_DIR [--decision]
"""
import glob
import json
import os
import re
import statistics
import sys

W = sys.argv[1]
THRESH = [(0.25, 2.0), (0.5, 5.0), (1.0, 10.0)]
WRONG, GROSS = (0.5, 5.0), (5.0, 10.0)
COND = {"day": "day", "day-dark": "dark", "day-night": "night"}


def load(pattern):
    recs = []
    for p in sorted(glob.glob(pattern)):
        recs += json.load(open(p))["queries"]
    return recs


def variants():
    """(triangulate, map side, query side, matcher) found in the work dir."""
    out = set()
    for p in glob.glob(f"{W}/*/eval-*.json"):
        m = re.match(r"eval-(\w+)-(\d+)-(\d+)\.(\w+)\.json", os.path.basename(p))
        if m:
            out.add((m[1], int(m[2]), int(m[3]), m[4]))
    return sorted(out, key=lambda v: (v[0], v[1], v[2], ["direct", "lighterglue", "auto"].index(v[3]) if v[3] in ("direct", "lighterglue", "auto") else 9))


def split(v, name):
    tri, ms, qs, m = v
    f = f"eval-{tri}-{ms}-{qs}.{m}.json"
    if name == "calibration":
        return load(f"{W}/lund-f[024]/{f}")
    if name == "test":
        return load(f"{W}/lund-f[135]/{f}")
    return load(f"{W}/herzjesus/{f}")


def within(r, t, a):
    return r["status"] == "LOCALIZED" and r.get("t_err_m") is not None and r["t_err_m"] <= t and r["r_err_deg"] <= a


def outside(r, sev):
    t, a = r.get("candidate_t_err_m"), r.get("candidate_r_err_deg")
    return t is not None and (t > sev[0] or a > sev[1])


def p50(xs):
    return statistics.median(xs) if xs else float("nan")


def recall_table():
    print("## Recall per split, condition and matcher\n")
    print("(25 cm, 2°) / (50 cm, 5°) / (1 m, 10°) in %; `wrong` = localized poses outside (0.5 m, 5°), `gross` = outside (5 m, 10°);")
    print("p50 ms = the whole query on this machine; `fallback` = share of auto's queries that ran LighterGlue.\n")
    print("| split | map/query px | condition | matcher | n | localized | recall | median t (m) | wrong | gross | p50 ms | fallback |")
    print("|---|---|---|---|---|---|---|---|---|---|---|---|")
    for name in ("calibration", "test", "herzjesus"):
        for v in variants():
            recs = split(v, name)
            for c, label in COND.items():
                rs = [r for r in recs if r["condition"] == c]
                if not rs:
                    continue
                n = len(rs)
                loc = [r for r in rs if r["status"] == "LOCALIZED"]
                rec = "/".join(f"{100.0 * sum(within(r, t, a) for r in rs) / n:.0f}" for t, a in THRESH)
                med = p50([r["t_err_m"] for r in loc if r.get("t_err_m") is not None])
                wrong = sum(outside(r, WRONG) for r in loc)
                gross = sum(outside(r, GROSS) for r in loc)
                total = p50([r["timing_ms"]["total"] for r in rs if "total" in r["timing_ms"]])
                fb = f"{100.0 * sum('fallback_matching' in r['timing_ms'] for r in rs) / n:.0f} %" if v[3] == "auto" else ""
                print(f"| {name} | {v[1]}/{v[2]} ({v[0]}) | {label} | {v[3]} | {n} | {len(loc)} | {rec} | {med:.3f} | {wrong} | {gross} | {total:.0f} | {fb} |")
    print()


def accuracy_table():
    print("## Does accuracy.horizontal_m cover the true error? (localized queries)\n")
    print("| split | map/query px | matcher | n | covered (%) | median predicted / true |")
    print("|---|---|---|---|---|---|")
    for name in ("calibration", "test"):
        for v in variants():
            loc = [r for r in split(v, name) if r["status"] == "LOCALIZED" and r.get("accuracy") and r.get("candidate_h_err_m") is not None]
            if not loc:
                continue
            cov = 100.0 * sum(r["accuracy"]["horizontal_m"] >= r["candidate_h_err_m"] for r in loc) / len(loc)
            ratio = p50([r["accuracy"]["horizontal_m"] / max(r["candidate_h_err_m"], 1e-3) for r in loc])
            print(f"| {name} | {v[1]}/{v[2]} ({v[0]}) | {v[3]} | {len(loc)} | {cov:.0f} | {ratio:.2f} |")
    print()


def risk_table(v, name):
    recs = split(v, name)
    print(f"### Risk-coverage, {name}, map/query {v[1]}/{v[2]} ({v[0]}), {v[3]}\n")
    print("| condition | accepted when | accepted / n | coverage (%) | outside (0.5 m, 5°) (%) | outside (5 m, 10°) (%) |")
    print("|---|---|---|---|---|---|")
    for c, label in COND.items():
        rs = [r for r in recs if r["condition"] == c]
        if not rs:
            continue
        rules = [("LOCALIZED (the decision)", lambda r: r["status"] == "LOCALIZED")]
        rules += [(f"≥ {k} inliers", (lambda k: lambda r: r.get("candidate_t_err_m") is not None and r["num_inliers"] >= k)(k)) for k in (0, 20, 40, 60, 100, 150)]
        for rule, ok in rules:
            acc = [r for r in rs if ok(r)]
            share = lambda sev: 100.0 * sum(outside(r, sev) for r in acc) / len(acc) if acc else 0.0
            print(f"| {label} | {rule} | {len(acc)} / {len(rs)} | {100.0 * len(acc) / len(rs):.0f} | {share(WRONG):.0f} | {share(GROSS):.0f} |")
    print()


recall_table()
accuracy_table()
for v in variants():
    if v[3] in ("lighterglue", "auto"):
        risk_table(v, "test")
