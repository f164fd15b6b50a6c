#!/usr/bin/env python3
"""Caps a (cmin-minimised) corpus at N files without losing edge coverage where possible:
greedy set cover over the per-file edges that libFuzzer's merge reports (`COV` lines of a
-merge_control_file). Usage: fuzz/cap_corpus.py <fuzz binary> <corpus dir> [N=200]"""
import os
import subprocess
import sys
import tempfile

binary, corpus = sys.argv[1], sys.argv[2]
cap = int(sys.argv[3]) if len(sys.argv) > 3 else 200
with tempfile.TemporaryDirectory() as tmp:
    ctl, empty = os.path.join(tmp, "ctl"), os.path.join(tmp, "out")
    os.mkdir(empty)
    subprocess.run([binary, "-merge=1", f"-merge_control_file={ctl}", "-use_counters=0", "-max_len=262144", "-rss_limit_mb=2048", empty, corpus],
                   check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    lines = open(ctl).read().splitlines()
n = int(lines[0])
files = lines[2:2 + n]
cov = {}
for l in lines[2 + n:]:
    if l.startswith("COV ") or l.startswith("FT "):
        parts = l.split()
        cov.setdefault(int(parts[1]), set()).update((parts[0], e) for e in parts[2:])
universe = set().union(*cov.values()) if cov else set()
chosen, covered = [], set()
while len(chosen) < cap:
    best = max(cov, key=lambda i: (len(cov[i] - covered), -os.path.getsize(files[i])), default=None)
    if best is None or not (cov[best] - covered):
        break
    chosen.append(best)
    covered |= cov.pop(best)
keep = {files[i] for i in chosen}
for f in files:
    if f not in keep:
        os.remove(f)
print(f"{corpus}: kept {len(keep)} of {n} files, {len(covered)}/{len(universe)} features+edges")
