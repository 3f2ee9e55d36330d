#!/usr/bin/env bash
# How mocapfix scales with the length of a recording (issue 17): for each length, the demo
# written as an EEGLAB .set, then
#   - `cat` of the file from the page cache (the floor for reading it),
#   - `mocapfix info` (load and summarise),
#   - `mocapfix correct --stages all` (wall time and peak resident memory by GNU time, and
#     the report's own per-stage times and peaks),
# and the ratios to `cat` and to the load.
#
# Usage: benches/scale.sh [SECONDS ...]   (default: 600; the issue's lengths are 600 3600 14400)
# Env:   MOCAPFIX (default target/release/mocapfix), WORK (default a temporary folder),
#        STAGES (default all), EXTRA (more options for correct, e.g. --no-expected-error),
#        FORMAT (default set; c3d for 4 h, whose correction beside the raw data is more than
#        the 4 GB a variable of a MAT v7 file can hold).
# Needs GNU time (/usr/bin/time, Debian package `time`) and python3.
set -euo pipefail
here=$(cd "$(dirname "$0")/.." && pwd)
bin=${MOCAPFIX:-$here/target/release/mocapfix}
stages=${STAGES:-all}
read -r -a extra <<< "${EXTRA:-}"
[ -x "$bin" ] || { echo "no $bin: run cargo build --release first" >&2; exit 1; }
[ -x /usr/bin/time ] || { echo "needs GNU time at /usr/bin/time (apt-get install time)" >&2; exit 1; }
work=${WORK:-$(mktemp -d)}
mkdir -p "$work"
lengths=("$@")
[ ${#lengths[@]} -gt 0 ] || lengths=(600)
echo "mocapfix $("$bin" --version | awk '{print $2}'), $(nproc) cores, stages $stages ${EXTRA:-}, in $work"
for s in "${lengths[@]}"; do
  set_file="$work/demo_$s.${FORMAT:-set}"
  "$bin" demo "$set_file" --seconds "$s" --seed 5 > /dev/null 2>&1 || { echo "demo $s s failed" >&2; exit 1; }
  cat "$set_file" > /dev/null
  t_cat=$( { /usr/bin/time -f %e cat "$set_file" > /dev/null; } 2>&1 )
  t_info=$( { /usr/bin/time -f %e "$bin" info "$set_file" > /dev/null; } 2>&1 )
  out="$work/out_$s"
  rm -rf "$out"
  /usr/bin/time -v -o "$work/time_$s.txt" "$bin" correct "$set_file" --stages "$stages" \
    --output-dir "$out" --report "$work/report_$s.json" "${extra[@]}" > "$work/correct_$s.txt"
  python3 - "$s" "$set_file" "$t_cat" "$t_info" "$work/time_$s.txt" "$work/report_$s.json" <<'EOF'
import json, os, sys
s, path, t_cat, t_info, time_file, report = sys.argv[1:]
t_cat, t_info = float(t_cat), float(t_info)
gnu = {}
for line in open(time_file):
    k, _, v = line.strip().rpartition(": ")
    gnu[k] = v
wall = gnu["Elapsed (wall clock) time (h:mm:ss or m:ss)"].split(":")
wall_s = sum(float(x) * 60 ** i for i, x in enumerate(reversed(wall)))
rss_gb = int(gnu["Maximum resident set size (kbytes)"]) * 1024 / 1e9
r = json.load(open(report))
t, peak = r["timing_s"], r.get("peak_rss_mb", {})
load = t["load"]
size_gb = os.path.getsize(path) / 1e9
print(f"\n{int(s)} s at 480 Hz ({size_gb:.2f} GB .{path.rsplit('.', 1)[-1]}): correct {wall_s:.1f} s wall, peak RSS {rss_gb:.2f} GB (GNU time)")
print(f"  cat {t_cat:.2f} s, info {t_info:.2f} s ({t_info / max(t_cat, 0.01):.1f}x cat), load {load:.2f} s, stages {t['stages']:.1f} s, store {t['store']:.2f} s")
print("  | stage | s | x load | peak GB |")
print("  |---|---|---|---|")
for k in r["stages"] + (["expected_error"] if "expected_error" in t else []):
    p = peak.get(k)
    print(f"  | {k} | {t[k]:.2f} | {t[k] / max(load, 0.01):.1f} | {'-' if p is None else f'{p / 1000:.2f}'} |")
parts = r.get("expected", {}).get("parts_s")
if parts:
    print("  expected-error pass: " + ", ".join(f"{k.replace('_', ' ')} {v:.1f} s" for k, v in parts.items()))
EOF
done
