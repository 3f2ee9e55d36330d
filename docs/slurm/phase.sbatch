#!/usr/bin/env bash
# One phase of a mocapfix study (submitted by submit_study.sh; PHASE, STUDY, OUTPUT, WORK and
# STAGES, with + for the commas sbatch --export cannot carry, come from --export). Array tasks
# (map, apply) handle block SLURM_ARRAY_TASK_ID (the line of WORK/blocks.tsv with that number).
#SBATCH --time=02:00:00
#SBATCH --cpus-per-task=2
#SBATCH --mem=8G
set -euo pipefail
index=()
if [ -n "${SLURM_ARRAY_TASK_ID:-}" ]; then index=(--index "$SLURM_ARRAY_TASK_ID"); fi
exec mocapfix batch "$STUDY" --output-dir "$OUTPUT" --stages "${STAGES//+/,}" \
  --phase "$PHASE" --work "$WORK" --jobs "${SLURM_CPUS_PER_TASK:-1}" --no-expected-error "${index[@]}"
