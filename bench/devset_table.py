#!/usr/bin/env python3
"""Tables of bench/devset.sh from its per-query records (`sensloc eval --json`).

Splits: CALIBRATION = lund folds 0, 2, 4 (odd frames); TEST = lund folds 1, 3, 5 (even frames),
and herzjesus-p8 (test only, shown apart). Every default is chosen on CALIBRATION; figures are
reported on TEST.
  python3 bench/devset_table.py WORK_DIR [--risk TAG] [--decision TAG [--negatives bench/decision_study.md]]
  (TAG: the end of a variant's name, e.g. `-final` for SIDES=640:800 TAG=-final)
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
        m = re.match(r"eval-([a-z]+)-(\d+)-(\d+)([\w+-]*)\.(\w+)\.json", os.path.basename(p))
        if m:
            out.add((m[1], int(m[2]), f"{m[3]}{m[4]}", m[5]))
    return sorted(out, key=lambda v: (v[0], v[1], int(re.match(r"\d+", v[2])[0]), v[2], ["direct", "lighterglue", "auto"].index(v[3]) if v[3] in ("direct", "lighterglue", "auto") else 9))


def split(v, name):
    """The records of one variant on one split, with the night runs of every extra seed."""
    tri, ms, qs, m = v
    d = {"calibration": "lund-f[024]", "test": "lund-f[135]"}.get(name, "herzjesus")
    return sum((load(f"{W}/{d}/eval-{tri}-{ms}-{qs}.{m}{s}.json") for s in ("", ".night-s*")), [])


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
    print("p50 ms = the whole query on this machine; `LighterGlue ran` = share of auto's queries that ran LighterGlue (both at once in low light, or as the fallback).\n")
    print("| split | map/query px | condition | matcher | n | localized | recall | median t (m) | wrong | gross | p50 ms | LighterGlue ran |")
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
                fb = f"{100.0 * sum(any('lighterglue' in k for k in r['timing_ms']) for r in rs) / n:.0f} %" if v[3] == "auto" else ""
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


def accepted(r, m, ratio, k):
    """The decision rule on a record whose accuracies were predicted with inflation K0."""
    a = r.get("accuracy")
    if r.get("candidate_t_err_m") is None or a is None:
        return False
    f = k / K0
    return r["num_inliers"] >= m and r["num_inliers"] >= ratio * r.get("num_matches", 0) and a["horizontal_m"] * f <= LIMITS[0] and a["vertical_m"] * f <= LIMITS[1] and a["heading_deg"] * f <= LIMITS[2]


K0 = 3.0
LIMITS = (1.0, 1.0, 5.0)


def rule_stats(recs, m, ratio, k):
    acc = [r for r in recs if accepted(r, m, ratio, k)]
    n = max(len(recs), 1)
    rec = [100.0 * sum(r["candidate_t_err_m"] <= t and r["candidate_r_err_deg"] <= a for r in acc) / n for t, a in THRESH]
    wrong = sum(outside(r, WRONG) for r in acc)
    gross = sum(outside(r, GROSS) for r in acc)
    h = [(r["accuracy"]["horizontal_m"] * k / K0, r["candidate_h_err_m"]) for r in acc if r.get("candidate_h_err_m") is not None]
    cover = 100.0 * sum(p >= e for p, e in h) / len(h) if h else float("nan")
    ratio_med = p50([p / max(e, 1e-3) for p, e in h])
    return rec, wrong, gross, cover, ratio_med, len(acc)


def negatives(path):
    """The must-fail cases of bench/decision_study.md: (inliers, matches, predicted horizontal m at K0)."""
    out = []
    for line in open(path):
        c = [x.strip() for x in line.strip().strip("|").split("|")]
        if len(c) == 8 and c[0] not in ("case", "correct") and not c[0].startswith("---") and "/" in c[4] and c[5] != "-":
            i, m = c[4].split("/")
            out.append((int(i), int(m), float(c[5])))
    return out


def decision_study(v, neg):
    """Chooses (min inliers, min inlier ratio, inflation) on CALIBRATION; reports it on TEST."""
    cal, test = split(v, "calibration"), split(v, "test") + split(v, "herzjesus")
    grid = [(m, ratio, k) for m in (15, 20, 25, 30, 35, 40, 50) for ratio in (0.0, 0.1, 0.2, 0.25, 0.3, 0.35, 0.4) for k in (1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5, 5.0)]
    ok = []
    for g in grid:
        rec, wrong, gross, cover, ratio_med, n_acc = rule_stats(cal, *g)
        fooled = sum(i >= g[0] and i >= g[1] * mm and p * g[2] / K0 <= LIMITS[0] for i, mm, p in neg)
        # No must-fail case accepted; never a gross error; at most 2 % of the accepted outside
        # (0.5 m, 5°); an honest accuracy: covers ≥ 75 % (margin over 68 %), median ≤ 3×.
        if fooled == 0 and gross == 0 and wrong <= 0.02 * max(n_acc, 1) and cover >= 75.0 and ratio_med <= 3.0:
            ok.append((rec[1], rec[0], g[0], g[1], g[2], g))
    print(f"### Decision rule for {v[3]}, map/query {v[1]}/{v[2]} ({v[0]}): chosen on calibration ({len(cal)} records, {len(neg)} must-fail cases), reported on test ({len(test)})\n")
    if not ok:
        print("no rule of the grid meets the constraints on calibration\n")
        return
    best = max(ok)[-1]
    print("| rule (min inliers, min ratio, inflation) | split | recall | wrong | gross | accuracy covers (%) | median predicted / true | accepted |")
    print("|---|---|---|---|---|---|---|---|")
    for g, tag in ((best, "chosen"), ((40, 0.3, 5.0), "old")):
        for name, recs in (("calibration", cal), ("test", test)):
            rec, wrong, gross, cover, ratio_med, n_acc = rule_stats(recs, *g)
            print(f"| {tag} {g} | {name} | {'/'.join(f'{x:.0f}' for x in rec)} | {wrong} | {gross} | {cover:.0f} | {ratio_med:.2f} | {n_acc} / {len(recs)} |")
    print()


recall_table()
accuracy_table()
if "--risk" in sys.argv:
    tag = sys.argv[sys.argv.index("--risk") + 1]
    for v in variants():
        if v[2].endswith(tag) and v[3] in ("lighterglue", "auto"):
            risk_table(v, "test")
if "--decision" in sys.argv:
    # Records made with inflation K0 (3×); must-fail cases from `bench/decision_study.py`'s table
    # made with the same binary (docs/eval.md, "Night").
    tag = sys.argv[sys.argv.index("--decision") + 1]
    neg = negatives(sys.argv[sys.argv.index("--negatives") + 1]) if "--negatives" in sys.argv else []
    for v in variants():
        if v[2].endswith(tag):
            decision_study(v, neg)
