#!/usr/bin/env bash
# The cluster path run for real (docs/slurm.md): starts a one-node SLURM on this machine
# (munged, slurmctld, slurmd; Debian's munge and slurm-wlm packages, as root), submits a small
# study through docs/slurm/submit_study.sh, waits for its map -> reduce -> apply -> report jobs
# and checks that the corrected files are byte for byte those of one local `mocapfix batch` run.
# The daemons, their configuration and state live in a temporary folder and are stopped on exit.
#
#   tests/slurm/one_node.sh [MOCAPFIX_BINARY]     (run by .ci/run; default target/release/mocapfix)
set -euo pipefail
repo="$(cd "$(dirname "$0")/../.." && pwd)"
bin="$(realpath "${1:-$repo/target/release/mocapfix}")"
[ -x "$bin" ] || { echo "no mocapfix binary at $bin (cargo build --release)" >&2; exit 1; }
[ "$(id -u)" = 0 ] || { echo "the one-node SLURM needs root (it starts munged and slurmd)" >&2; exit 1; }
for c in munged slurmctld slurmd sbatch squeue sacct; do
  command -v "$c" >/dev/null || { echo "$c is missing: apt-get install slurm-wlm munge" >&2; exit 1; }
done

tmp="$(mktemp -d /tmp/mocapfix-slurm.XXXXXX)"
pids=()
cleanup() {
  status=$?
  for p in "${pids[@]}"; do kill "$p" 2>/dev/null || true; done
  for p in "${pids[@]}"; do wait "$p" 2>/dev/null || true; done
  if [ "$status" != 0 ]; then
    echo "--- SLURM logs ($tmp) ---" >&2
    tail -n 30 "$tmp"/log/*.log "$tmp"/work/logs/* >&2 2>/dev/null || true
  else
    rm -rf "$tmp"
  fi
  exit "$status"
}
trap cleanup EXIT
mkdir -p "$tmp"/{log,state,spool/slurmd-"$(hostname -s)",munge,bin}
chmod 755 "$tmp"

# munge: its own key, socket and state, so a munged the machine already runs is left alone.
dd if=/dev/urandom of="$tmp/munge/munge.key" bs=1024 count=1 status=none
chmod 400 "$tmp/munge/munge.key"
sock="$tmp/munge/munge.socket"
munged --foreground --force --key-file="$tmp/munge/munge.key" --socket="$sock" \
  --pid-file="$tmp/munge/munged.pid" --seed-file="$tmp/munge/seed" \
  --log-file="$tmp/log/munged.log" >>"$tmp/log/munged.log" 2>&1 &
pids+=($!)

host="$(hostname -s)"
cpus="$(nproc)"
mem_mb=$(( $(awk '/MemTotal/ {print $2}' /proc/meminfo) / 1024 - 1024 ))
export SLURM_CONF="$tmp/slurm.conf"
cat > "$SLURM_CONF" <<CONF
ClusterName=mocapfix-ci
SlurmctldHost=$host(127.0.0.1)
SlurmUser=root
SlurmdUser=root
AuthType=auth/munge
AuthInfo=socket=$sock
CredType=cred/munge
SlurmctldPort=16817
SlurmdPort=16818
StateSaveLocation=$tmp/state
SlurmdSpoolDir=$tmp/spool/slurmd-%n
SlurmctldPidFile=$tmp/slurmctld.pid
SlurmdPidFile=$tmp/slurmd.pid
SlurmctldLogFile=$tmp/log/slurmctld.log
SlurmdLogFile=$tmp/log/slurmd.log
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
JobCompType=jobcomp/filetxt
JobCompLoc=$tmp/log/jobcomp.txt
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU_Memory
ReturnToService=2
MpiDefault=none
SwitchType=switch/none
MailProg=/bin/true
NodeName=$host NodeAddr=127.0.0.1 CPUs=$cpus RealMemory=$mem_mb State=UNKNOWN
PartitionName=ci Nodes=$host Default=YES MaxTime=INFINITE State=UP
CONF
for i in $(seq 50); do [ -S "$sock" ] && break; sleep 0.1; done
slurmctld -D -i -f "$SLURM_CONF" >>"$tmp/log/slurmctld.out.log" 2>&1 &
pids+=($!)
slurmd -D -f "$SLURM_CONF" >>"$tmp/log/slurmd.out.log" 2>&1 &
pids+=($!)
for i in $(seq 100); do
  state="$(sinfo -h -N -o %t 2>/dev/null || true)"
  case "$state" in idle*|mix*|alloc*) break ;; esac
  sleep 0.2
done
echo "one-node SLURM up: node $host ($cpus CPUs, $mem_mb MB), state ${state:-none}"
case "$state" in idle*|mix*|alloc*) ;; *) echo "the node did not come up" >&2; exit 1 ;; esac

# A small study: two subjects, two blocks each (C3D and EEGLAB .set, the demo's recordings
# with different dead markers), written by mocapfix itself.
study="$tmp/study"
mkdir -p "$study/s1" "$study/s2" "$tmp/demo"
make_block() { # OUT SEED DEAD
  local ext="${1##*.}"
  "$bin" demo "$tmp/demo/b.$ext" --seconds 12 --seed "$2" --dead "$3" >/dev/null
  mv "$tmp/demo/b.$ext" "$study/$1"
}
make_block s1/b1.set 11 22
make_block s1/b2.c3d 12 22
make_block s2/b1.c3d 21 3,22
make_block s2/b2.set 22 22
# And a block no reader can read (a C3D cut inside its first frame): one batch run reports it failed and
# corrects the others without it; the cluster path must do the same, not stall.
head -c 2000 "$study/s1/b2.c3d" > "$study/s2/b3.c3d"
stages=within,between,across,outlier,posture,pca
# A .set stores the date of its correction: fixed, so the bytes can be compared.
export SOURCE_DATE_EPOCH=1798000000

# One local run: the reference (the phases make no expected-error estimate, so neither does it).
if "$bin" batch "$study" --output-dir "$tmp/one" --stages "$stages" --no-expected-error >"$tmp/log/one.log" 2>&1; then
  echo "the local run did not report the broken block" >&2; exit 1
fi
grep -q "b3.c3d" "$tmp/log/one.log" || { cat "$tmp/log/one.log" >&2; exit 1; }

# The documented way: docs/slurm/submit_study.sh with mocapfix on PATH. This node has $cpus
# CPUs, fewer than phase.sbatch asks for, so the resources are set as a site would.
ln -s "$bin" "$tmp/bin/mocapfix"
export PATH="$tmp/bin:$PATH"
export MOCAPFIX_SBATCH_ARGS="--cpus-per-task=1 --mem=2G --time=00:10:00"
cd "$tmp"
# Submits the study to OUTPUT with WORK; prints the job ids (map,reduce,apply,report).
submit_study() {
  local out ids
  out="$(bash "$repo/docs/slurm/submit_study.sh" "$study" "$1" "$2" "$stages")"
  echo "$out" >&2
  ids="$(echo "$out" | sed -n 's/.*map \([0-9]*\), reduce \([0-9]*\), apply \([0-9]*\), report \([0-9]*\)$/\1,\2,\3,\4/p')"
  [ -n "$ids" ] || { echo "submit_study.sh printed no job ids" >&2; return 1; }
  echo "$ids"
}
ids="$(submit_study "$tmp/slurm-out" "$tmp/work")"

# Waits for jobs to leave the queue (at most 10 minutes).
wait_for() {
  local t0=$SECONDS
  while [ -n "$(squeue -h -j "$1" -o %i 2>/dev/null)" ]; do
    if [ $((SECONDS - t0)) -gt 600 ]; then
      squeue -j "$1" >&2; echo "the jobs did not finish in 10 minutes" >&2; exit 1
    fi
    sleep 1
  done
  echo "jobs finished in $((SECONDS - t0)) s"
}
wait_for "$ids"
state() { scontrol show job "$1" | tr ' ' '\n' | sed -n 's/^JobState=//p' | sort | uniq -c | awk '{print $1, $2}' | paste -sd' '; }
IFS=, read -r map reduce apply report <<< "$ids"
echo "map: $(state "$map"); reduce: $(state "$reduce"); apply: $(state "$apply"); report: $(state "$report")"
# The broken block's map and apply tasks fail, the others complete; reduce completes without
# it; the report job writes the report and fails, as one batch run exits 1, since a block failed.
expect() { [ "$(state "$2")" = "$3" ] || { echo "$1: $(state "$2"), not $3" >&2; exit 1; }; }
expect map "$map" "4 COMPLETED 1 FAILED"
expect reduce "$reduce" "1 COMPLETED"
expect apply "$apply" "4 COMPLETED 1 FAILED"
expect report "$report" "1 FAILED"
grep -q "1 blocks failed" "$tmp"/work/logs/mocapfix-report-* || { echo "the report job did not name the failed block" >&2; exit 1; }

# The corrected files: byte for byte those of the local run.
for f in s1/b1.set s1/b2.c3d s2/b1.c3d s2/b2.set; do
  cmp "$tmp/one/$f" "$tmp/slurm-out/$f" || { echo "$f differs between one batch run and SLURM" >&2; exit 1; }
done
[ ! -e "$tmp/slurm-out/s2/b3.c3d" ] || { echo "the broken block has an output" >&2; exit 1; }
# Both reports: four blocks done, the broken one failed, naming it.
for r in "$tmp/one/batch-report.json" "$tmp/slurm-out/batch-report.json"; do
  python3 - "$r" <<'PY'
import json, sys
blocks = json.load(open(sys.argv[1]))["blocks"]
status = sorted((b["path"].split("/")[-2] + "/" + b["path"].split("/")[-1], b["status"]) for b in blocks)
want = [("s1/b1.set", "done"), ("s1/b2.c3d", "done"), ("s2/b1.c3d", "done"), ("s2/b2.set", "done"), ("s2/b3.c3d", "failed")]
assert [(p, s.lower()) for p, s in status] == want, (sys.argv[1], status)
PY
done
echo "SLURM: 4 blocks byte-identical to one batch run, the broken block reported failed"

# A map task that dies before writing its file (killed, out of time; here a stand-in for
# mocapfix that exits at block 1's map): reduce fails naming the block, apply is cancelled
# (its dependency can no longer be met), the report fails; nothing is left pending.
mkdir -p "$tmp/shim"
cat > "$tmp/shim/mocapfix" <<SHIM
#!/usr/bin/env bash
case " \$* " in *" --phase map "*" --index 1 "*) echo "killed (stand-in)" >&2; exit 137 ;; esac
exec "$bin" "\$@"
SHIM
chmod +x "$tmp/shim/mocapfix"
ids="$(PATH="$tmp/shim:$PATH" submit_study "$tmp/slurm-dead" "$tmp/work-dead")"
wait_for "$ids"
IFS=, read -r map reduce apply report <<< "$ids"
echo "map: $(state "$map"); reduce: $(state "$reduce"); apply: $(state "$apply"); report: $(state "$report")"
expect map "$map" "3 COMPLETED 2 FAILED"
expect reduce "$reduce" "1 FAILED"
expect apply "$apply" "1 CANCELLED"
expect report "$report" "1 FAILED"
grep -q "has not finished block 1" "$tmp"/work-dead/logs/mocapfix-reduce-* || { tail "$tmp"/work-dead/logs/* >&2; echo "reduce did not name the block" >&2; exit 1; }
[ ! -e "$tmp/slurm-dead/s1" ] || { echo "blocks were stored without a reduction" >&2; exit 1; }
echo "SLURM: a map task that dies stops the study at reduce, naming the block; nothing left pending"
