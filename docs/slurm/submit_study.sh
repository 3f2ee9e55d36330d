#!/usr/bin/env bash
# Submits a mocapfix study to SLURM as four dependent jobs: a map job array (one task per
# block), one reduce job, an apply job array, one report job. See docs/slurm.md.
#
#   docs/slurm/submit_study.sh STUDY OUTPUT WORK [STAGES]
#
# STUDY: a folder per subject or a manifest (.csv/.tsv); OUTPUT: where corrected blocks go
# (OUTPUT/SUBJECT/NAME); WORK: a shared folder for the phases' small files and the jobs' logs.
# Every path must be readable from the compute nodes; they are made absolute here, so the jobs
# do not depend on the folder they start in.
#
# Site options: MOCAPFIX_SBATCH_ARGS is passed to every sbatch (e.g. "--partition=short
# --account=lab --cpus-per-task=2 --mem=4G"; it overrides the #SBATCH lines of
# docs/slurm/phase.sbatch), as are sbatch's own SBATCH_* variables (SBATCH_PARTITION, ...).
# mocapfix must be on PATH here and in the jobs (the jobs get this shell's environment).
set -euo pipefail
[ $# -ge 3 ] || { sed -n '5p' "$0" | sed 's/^# *//' >&2; exit 2; }
stages="${4:-within,between,across,outlier,posture,pca}"
command -v mocapfix >/dev/null || { echo "mocapfix is not on PATH" >&2; exit 1; }
mkdir -p "$2" "$3/logs"
study="$(realpath "$1")"; output="$(realpath "$2")"; work="$(realpath "$3")"
here="$(cd "$(dirname "$0")" && pwd)"
for v in "$study" "$output" "$work"; do
  case "$v" in *,*) echo "sbatch --export cannot pass a comma in a path: $v" >&2; exit 1 ;; esac
done
read -r -a site <<< "${MOCAPFIX_SBATCH_ARGS:-}"
# The blocks, numbered the way the phases' --index numbers them.
mocapfix batch "$study" --output-dir "$output" --stages "$stages" --list > "$work/blocks.tsv"
n=$(wc -l < "$work/blocks.tsv")
[ "$n" -gt 0 ] || { echo "$study: no blocks" >&2; exit 1; }
last=$((n - 1))
env=ALL,STUDY="$study",OUTPUT="$output",WORK="$work",STAGES="${stages//,/+}"
submit() { # PHASE LOG [sbatch options...]
  local phase="$1" log="$2"; shift 2
  sbatch --parsable --chdir="$work" -o "$work/logs/$log" -J "mocapfix-$phase" \
    --export="$env",PHASE="$phase" "${site[@]}" "$@" "$here/phase.sbatch"
}
# A map task that fails records its block as failed (the study goes on without it, as in one
# batch run), so reduce runs after every map task has ended; it refuses a block whose map task
# never wrote its file (killed, out of time). A job whose dependency can no longer be met is
# cancelled rather than left pending.
map=$(submit map "%x-%A_%a.out" --array=0-"$last")
reduce=$(submit reduce "%x-%j.out" --dependency=afterany:"$map" --kill-on-invalid-dep=yes)
apply=$(submit apply "%x-%A_%a.out" --array=0-"$last" --dependency=afterok:"$reduce" --kill-on-invalid-dep=yes)
report=$(submit report "%x-%j.out" --dependency=afterany:"$apply" --kill-on-invalid-dep=yes)
echo "$n blocks (listed in $work/blocks.tsv): map $map, reduce $reduce, apply $apply, report $report"
