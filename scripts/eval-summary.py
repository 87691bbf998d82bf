#!/usr/bin/env python3
"""Summarise `teleop-robot-site eval --json` output (stdin) as the README's Markdown tables."""
import json
import statistics as st
import sys
from collections import defaultdict

runs = json.load(sys.stdin)["runs"]
g = defaultdict(list)
for r in runs:
    g[r["filter"]].append(r)


def mean(rs, k):
    v = [r[k] for r in rs if r.get(k) is not None]
    return st.mean(v) if v else float("nan")


print("| filter | runs | runs with faults | faults | RMS (mm) | RMS lag-comp (mm) | lag (ms) "
      "| Comm. jerk | Exe. jerk | exe/comm | SPARC | peak q'/limit |")
print("|---|---|---|---|---|---|---|---|---|---|---|---|")
for f in ["none", "paper", "paper+safety", "smooth"]:
    rs = g.get(f, [])
    if not rs:
        continue
    print(f"| {f} | {len(rs)} | {sum(1 for r in rs if r['faults'] > 0)} | "
          f"{sum(r['faults'] for r in rs)} | {mean(rs, 'rms_mm'):.1f} | "
          f"{mean(rs, 'rms_lagcomp_mm'):.1f} | {mean(rs, 'lag_ms'):.0f} | "
          f"{mean(rs, 'jerk_cmd'):.2e} | {mean(rs, 'jerk_exe'):.2e} | "
          f"{mean(rs, 'jerk_exe') / mean(rs, 'jerk_cmd'):.3f} | {mean(rs, 'sparc_exe'):.2f} | "
          f"{mean(rs, 'peak_joint_speed_frac'):.2f} |")
if g.get("paper") and g.get("smooth"):
    print()
    print("| task | RMS paper → smooth (mm) | ratio | RMS lag-comp paper → smooth (mm) | ratio "
          "| Exe. jerk paper → smooth |")
    print("|---|---|---|---|---|---|")
    for t in sorted({r["task"] for r in runs}):
        p = [r for r in g["paper"] if r["task"] == t]
        s = [r for r in g["smooth"] if r["task"] == t]
        print(f"| {t} | {mean(p, 'rms_mm'):.1f} → {mean(s, 'rms_mm'):.1f} | "
              f"{mean(s, 'rms_mm') / mean(p, 'rms_mm'):.2f} | "
              f"{mean(p, 'rms_lagcomp_mm'):.1f} → {mean(s, 'rms_lagcomp_mm'):.1f} | "
              f"{mean(s, 'rms_lagcomp_mm') / mean(p, 'rms_lagcomp_mm'):.2f} | "
              f"{mean(p, 'jerk_exe'):.2e} → {mean(s, 'jerk_exe'):.2e} |")
if any(r.get("peak_force_n") is not None for r in runs):
    # Contact: per task and filter, over the seeds.
    print()
    print("| task | filter | peak F max (N) | mean contact F (N) | contact (s) | force holds "
          "| collision alarms | faults |")
    print("|---|---|---|---|---|---|---|---|")
    for t in sorted({r["task"] for r in runs}):
        for f in ["none", "paper", "paper+safety", "smooth"]:
            rs = [r for r in g.get(f, []) if r["task"] == t]
            if not rs:
                continue
            peaks = [r["peak_force_n"] for r in rs if r.get("peak_force_n") is not None]
            print(f"| {t} | {f} | {max(peaks) if peaks else float('nan'):.1f} | "
                  f"{mean(rs, 'mean_contact_force_n'):.1f} | {mean(rs, 'contact_s'):.1f} | "
                  f"{sum(r.get('force_holds', 0) for r in rs)} | "
                  f"{sum(r.get('collision_alarms', 0) for r in rs)} | "
                  f"{sum(r['faults'] for r in rs)} |")
