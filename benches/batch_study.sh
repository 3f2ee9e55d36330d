#!/usr/bin/env bash
# The whole-study benchmark (README, "Batch"): a synthetic study of 4 subjects x 3 blocks x
# 10 min at 480 Hz from `mocapfix demo`; head marker 3 dead in one block of subject 1 (the
# between-block stage must fill it) and torso marker 9 dead in every block of subject 4 (the
# across-subject stage must fill it); the right knee (22) dead everywhere, as in the lab.
# Prints the batch time, the time to load the same files alone (`mocapfix info`), their
# ratio, and checks the two dead markers were filled. Usage: benches/batch_study.sh [DIR]
set -euo pipefail
cd "$(dirname "$0")/.."
bin="${MOCAPFIX:-target/release/mocapfix}"
dir="${1:-/tmp/mocapfix-batch-bench}"
seconds="${SECONDS_PER_BLOCK:-600}"
[ -x "$bin" ] || cargo build --release
rm -rf "$dir" && mkdir -p "$dir/study"
for s in 1 2 3 4; do
  for b in 1 2 3; do
    dead=22
    if [ "$s" = 1 ] && [ "$b" = 2 ]; then dead=3,22; fi
    if [ "$s" = 4 ]; then dead=9,22; fi
    mkdir -p "$dir/study/sub$s"
    "$bin" demo "$dir/study/sub$s/block$b.c3d" --seconds "$seconds" --seed "$s$b" --dead "$dead" 2>/dev/null
    rm -f "$dir/study/sub$s/block$b.truth."*
  done
done
t0=$(date +%s.%N)
for f in "$dir"/study/*/*.c3d; do "$bin" info "$f" --json >/dev/null; done
t1=$(date +%s.%N)
"$bin" batch "$dir/study" --output-dir "$dir/out" --jobs "${JOBS:-2}" 2>/dev/null
t2=$(date +%s.%N)
python3 - "$dir/out/batch-report.json" "$t0" "$t1" "$t2" <<'PY'
import json, sys
r = json.load(open(sys.argv[1]))
t0, t1, t2 = map(float, sys.argv[2:5])
load, total = t1 - t0, t2 - t1
print(f"load alone (mocapfix info on 12 blocks): {load:.1f} s")
print(f"batch, all stages: {total:.1f} s (load {r['load_s']:.1f}, stages {r['stages_s']:.1f}, store {r['store_s']:.1f}); ratio to loading alone {total / load:.1f}x")
subjects = r["corrected_subjects"]
between = [f for s, rep in zip(subjects, r["stage_report"]["between"]) for f in rep["fills"] if s == "sub1"]
across = r["stage_report"]["across"]["fills"]
b = [f for f in between if f["marker"] == 3 and f["block"] == 1]
a = [f for f in across if f["marker"] == 9 and f["block"] == subjects.index("sub4")]
ok = bool(b) and all(f["filled"] > 0 for f in b) and len(a) == 3 and all(f["filled"] > 0 for f in a)
for f in b:
    print(f"between: sub1 block2 marker 3: {f['filled']} samples filled, {f['left']} left, donors {f['donors']}")
for f in a:
    print(f"across: sub4 block{f['subject_block'] + 1} marker 9: {f['filled']} filled, {f['left']} left, scale {f['scale']:.3f}")
print("dead markers filled:", "yes" if ok else "NO")
sys.exit(0 if ok else 1)
PY
