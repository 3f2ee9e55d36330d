#!/usr/bin/env bash
# Submits a mocapfix study to SLURM as four dependent jobs: a map job array (one task per
# block), one reduce job, an apply job array, one report job. See docs/slurm.md.
#
#   docs/slurm/submit_study.sh STUDY OUTPUT WORK [STAGES]
#
# STUDY: a folder per subject or a manifest (.csv/.tsv); OUTPUT: where corrected blocks go
# (OUTPUT/SUBJECT/NAME); WORK: a shared folder for the phases' small files. Site options
# (partition, account, modules) go in SBATCH_* variables or the #SBATCH lines of
# docs/slurm/phase.sbatch.
set -euo pipefail
study="$1"; output="$2"; work="$3"
stages="${4:-within,between,across,outlier,posture,pca}"
here="$(cd "$(dirname "$0")" && pwd)"
mkdir -p "$work/logs"
# The number of blocks, counted the way mocapfix counts them.
n=$(mocapfix batch "$study" --output-dir "$output" --stages "$stages" --phase map --work "$work" --index 999999999 2>&1 \
      | sed -n 's/.*the study has \([0-9]*\) blocks.*/\1/p')
[ -n "$n" ] || { echo "could not read the study $study" >&2; exit 1; }
last=$((n - 1))
common=(-o "$work/logs/%x-%A_%a.out")
map=$(sbatch --parsable "${common[@]}" -J mocapfix-map --array=0-"$last" --export=ALL,PHASE=map,STUDY="$study",OUTPUT="$output",WORK="$work",STAGES="$stages" "$here/phase.sbatch")
reduce=$(sbatch --parsable "${common[@]}" -J mocapfix-reduce --dependency=afterok:"$map" --export=ALL,PHASE=reduce,STUDY="$study",OUTPUT="$output",WORK="$work",STAGES="$stages" "$here/phase.sbatch")
apply=$(sbatch --parsable "${common[@]}" -J mocapfix-apply --array=0-"$last" --dependency=afterok:"$reduce" --export=ALL,PHASE=apply,STUDY="$study",OUTPUT="$output",WORK="$work",STAGES="$stages" "$here/phase.sbatch")
report=$(sbatch --parsable "${common[@]}" -J mocapfix-report --dependency=afterany:"$apply" --export=ALL,PHASE=report,STUDY="$study",OUTPUT="$output",WORK="$work",STAGES="$stages" "$here/phase.sbatch")
echo "$n blocks: map $map, reduce $reduce, apply $apply, report $report"
