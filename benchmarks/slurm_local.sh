#!/usr/bin/env bash
# Run a Snakemake study on a one-node SLURM cluster on this machine and check that it gives
# the same results as a local run ("Beyond one machine").
#
# Usage (as root; Debian/Ubuntu):
#   bash benchmarks/slurm_local.sh [options] [-- extra snakemake args]
#     -d DIR      workflow folder to run in (default: the project root)
#     -s FILE     Snakefile (default: DIR/Snakefile)
#     -c FILE     --configfile for the study (default: none, the workflow's default config)
#     -o LIST     output folders or files to compare, relative to DIR, comma-separated
#                 (default: results)
#     -x REGEX    paths to leave out of the comparison (default: the files that record a run, see
#                 EXCLUDE below: each case's provenance.json, its report pages and the study summary)
#     -r DIR      report folder (default: /tmp/slurm_local): manifests, diff, timings, slurm.conf
#     -n          set up and check the cluster only, run nothing
#     -k          stop the cluster daemons started by this script, then exit
#   e.g. the three-case study:
#     bash benchmarks/slurm_local.sh -c config/studies/three_phantoms.yaml
#
# What it does:
#   1. apt-get update; apt-get install slurm-wlm munge (only when slurmctld is missing).
#   2. Writes /etc/slurm/slurm.conf for one node "localhost" (CPUs from nproc, RealMemory from
#      free -m minus a margin, partition debug Default=YES; proctrack/linuxproc, task/none, no
#      accounting, select/cons_tres with CR_Core_Memory, ReturnToService=2, MinJobAge=600 so that
#      finished jobs stay visible to squeue), starts munged, slurmctld and slurmd, and waits until
#      `sinfo` shows the node idle.
#   3. Runs the study locally (profiles/local, --forceall) and hashes the outputs, then runs it
#      again through SLURM (profiles/slurm: --executor slurm, --slurm-status-command squeue,
#      --slurm-no-account; --forceall) and hashes them again.
#   4. Compares: identical files by SHA-256; for JSON files that differ, every numeric value that
#      differs by more than a relative 1e-9, and every other difference. Exit status 0 only when
#      the runs agree. Prints versions, sinfo, the SLURM state of every job, and wall times.
#   The snakemake-executor-plugin-slurm must be installed (pip install
#   snakemake-executor-plugin-slurm); the script says so and stops otherwise.
# Known to work: Debian 12, slurm-wlm 22.05.8, munge 0.5.15, Snakemake 9.27,
#   snakemake-executor-plugin-slurm 2.8.0.
set -euo pipefail

HERE="$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)"
ROOT="$(cd "$HERE/.." && pwd)"
WORKDIR="$ROOT"
SNAKEFILE=""
CONFIGFILE=""
OUTPUTS="results"
# Files under results/ that exist to record a run (when, where, how long): every other result file
# must be byte-identical between the local and the SLURM run. Stage times and the like are kept out
# of the results by the workflow (logs/{case}/{stage}.run.json, gathered into provenance.json).
EXCLUDE='(^|/)provenance\.json$|(^|/)report/|(^|/)_study/|\.benchmark\.tsv$|\.log$'
EXCLUDE_WHY="provenance.json (the run's record: date, host, stage times and memory), report/ (pages that show that record and the date), _study/ (the study summary: times, memory, date)"
DEFAULT_EXCLUDE="$EXCLUDE"
REPORT=/tmp/slurm_local
SETUP_ONLY=0
STOP=0
while getopts "d:s:c:o:x:r:nkh" opt; do
  case "$opt" in
    d) WORKDIR="$(cd "$OPTARG" && pwd)" ;;
    s) SNAKEFILE="$OPTARG" ;;
    c) CONFIGFILE="$OPTARG" ;;
    o) OUTPUTS="$OPTARG" ;;
    x) EXCLUDE="$OPTARG" ;;
    r) REPORT="$OPTARG" ;;
    n) SETUP_ONLY=1 ;;
    k) STOP=1 ;;
    h) sed -n '2,/^set -euo/p' "$0" | sed '$d'; exit 0 ;;
    *) echo "see: bash $0 -h" >&2; exit 2 ;;
  esac
done
shift $((OPTIND - 1))
[ "${1:-}" = "--" ] && shift
EXTRA=("$@")

STATE=/var/lib/slurm-local     # pid files, spool, state, logs of this cluster
CONF=/etc/slurm/slurm.conf
mkdir -p "$REPORT"
say() { printf '[slurm_local %s] %s\n' "$(date +%H:%M:%S)" "$*"; }
die() { say "ERROR: $*" >&2; exit 1; }

stop_cluster() {
  local name pidfile pid
  for name in slurmd slurmctld munged; do
    pidfile="$STATE/$name.pid"
    [ -f "$pidfile" ] || continue
    pid="$(cat "$pidfile")"
    if kill -0 "$pid" 2>/dev/null; then
      say "stopping $name (pid $pid)"; kill "$pid"
      for _ in $(seq 1 20); do  # gone, or a zombie waiting for its parent
        kill -0 "$pid" 2>/dev/null || break
        [ "$(awk '{print $3}' "/proc/$pid/stat" 2>/dev/null)" = Z ] && break
        sleep 0.5
      done
    fi
    rm -f "$pidfile"
  done
}

if [ "$STOP" = 1 ]; then stop_cluster; exit 0; fi
[ "$(id -u)" = 0 ] || die "run as root (installs packages and starts the SLURM daemons)"

# ---------------------------------------------------------------- 1. packages
if ! command -v slurmctld >/dev/null || ! command -v munged >/dev/null; then
  say "installing slurm-wlm and munge"
  apt-get update
  DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends slurm-wlm munge
fi
python -c "import snakemake_executor_plugin_slurm" 2>/dev/null \
  || die "snakemake-executor-plugin-slurm is not installed: pip install snakemake-executor-plugin-slurm"

# ---------------------------------------------------------------- 2. cluster
mkdir -p "$STATE"/{spool,state,log} /etc/slurm
CPUS="$(nproc)"
MEM_TOTAL="$(free -m | awk '/^Mem:/ {print $2}')"
MEM_MARGIN=$(( MEM_TOTAL / 10 > 1024 ? MEM_TOTAL / 10 : 1024 ))
REALMEM=$(( MEM_TOTAL - MEM_MARGIN ))
cat > "$CONF.new" <<EOF
# Written by benchmarks/slurm_local.sh: a one-node cluster on localhost.
ClusterName=localcluster
SlurmctldHost=localhost
SlurmUser=root
AuthType=auth/munge
MpiDefault=none
SwitchType=switch/none
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
SchedulerType=sched/backfill
SelectType=select/cons_tres
SelectTypeParameters=CR_Core_Memory
AccountingStorageType=accounting_storage/none
JobAcctGatherType=jobacct_gather/none
JobCompType=jobcomp/none
ReturnToService=2
MinJobAge=600
SlurmctldPidFile=$STATE/slurmctld.pid
SlurmdPidFile=$STATE/slurmd.pid
SlurmdSpoolDir=$STATE/spool
StateSaveLocation=$STATE/state
SlurmctldLogFile=$STATE/log/slurmctld.log
SlurmdLogFile=$STATE/log/slurmd.log
NodeName=localhost NodeAddr=127.0.0.1 CPUs=$CPUS RealMemory=$REALMEM State=UNKNOWN
PartitionName=debug Nodes=localhost Default=YES MaxTime=INFINITE State=UP
EOF
if ! cmp -s "$CONF.new" "$CONF" 2>/dev/null; then
  [ -f "$CONF" ] && cp "$CONF" "$CONF.bak"
  mv "$CONF.new" "$CONF"
  say "wrote $CONF (CPUs=$CPUS RealMemory=$REALMEM MB); restarting daemons"
  stop_cluster
  sleep 1
else
  rm -f "$CONF.new"
fi
cp "$CONF" "$REPORT/slurm.conf"

running() { [ -f "$STATE/$1.pid" ] && kill -0 "$(cat "$STATE/$1.pid")" 2>/dev/null; }

if ! running munged; then
  [ -s /etc/munge/munge.key ] || { mungekey --create --keyfile=/etc/munge/munge.key; }
  chown munge:munge /etc/munge/munge.key && chmod 0400 /etc/munge/munge.key
  mkdir -p /run/munge /var/log/munge /var/lib/munge
  chown munge:munge /run/munge /var/log/munge /var/lib/munge
  say "starting munged"
  runuser -u munge -- /usr/sbin/munged --pid-file=/run/munge/munged.pid
  sleep 1
  cp /run/munge/munged.pid "$STATE/munged.pid"
fi
munge -n | unmunge >/dev/null || die "munge does not work (see /var/log/munge/munged.log)"
if ! running slurmctld; then say "starting slurmctld"; /usr/sbin/slurmctld; fi
if ! running slurmd; then say "starting slurmd"; /usr/sbin/slurmd -N localhost; fi

say "waiting for the node to be idle"
for i in $(seq 1 60); do
  st="$(sinfo -h -n localhost -o %t 2>/dev/null | head -1 || true)"
  case "$st" in
    idle|mix|alloc) break ;;
    down*|drain*|drng*) scontrol update nodename=localhost state=resume 2>/dev/null || true ;;
  esac
  sleep 1
done
sinfo | tee "$REPORT/sinfo.txt"
[ "$(sinfo -h -n localhost -o %t | head -1)" = idle ] \
  || die "node not idle after 60 s: see $STATE/log/slurmd.log and $STATE/log/slurmctld.log"

{
  echo "slurm: $(sinfo --version)"
  echo "munge: $(munge --version 2>&1 | head -1)"
  echo "snakemake: $(snakemake --version)"
  echo "snakemake-executor-plugin-slurm: $(python -c 'import importlib.metadata as m; print(m.version("snakemake-executor-plugin-slurm"))')"
  echo "python: $(python -V 2>&1)"
} | tee "$REPORT/versions.txt"
[ "$SETUP_ONLY" = 1 ] && { say "cluster up (-n: nothing run)"; exit 0; }

# ---------------------------------------------------------------- 3. local run, SLURM run
cd "$WORKDIR"
SMK=(snakemake --forceall)
[ -n "$SNAKEFILE" ] && SMK+=(--snakefile "$SNAKEFILE")
[ -n "$CONFIGFILE" ] && SMK+=(--configfile "$CONFIGFILE")
IFS=, read -r -a OUTS <<< "$OUTPUTS"

manifest() {  # sha256 of every file under the output paths, sorted, minus the excluded ones
  find "${OUTS[@]}" -type f 2>/dev/null | grep -Ev "$EXCLUDE" | LC_ALL=C sort | xargs -r sha256sum
}
excluded() {  # the files left out of the comparison
  find "${OUTS[@]}" -type f 2>/dev/null | grep -E "$EXCLUDE" | LC_ALL=C sort
}
snapshot() {  # copy of the outputs, for the detailed comparison of JSON files
  rm -rf "$REPORT/$1"; mkdir -p "$REPORT/$1"
  find "${OUTS[@]}" -type f -name '*.json' 2>/dev/null | while read -r f; do
    mkdir -p "$REPORT/$1/$(dirname "$f")"; cp "$f" "$REPORT/$1/$f"; done
}

say "local run in $WORKDIR: ${SMK[*]} --profile $ROOT/profiles/local ${EXTRA[*]:-}"
t0=$(date +%s.%N)
"${SMK[@]}" --profile "$ROOT/profiles/local" "${EXTRA[@]}" > "$REPORT/local.log" 2>&1 \
  || { tail -30 "$REPORT/local.log"; die "local run failed (log: $REPORT/local.log)"; }
t1=$(date +%s.%N)
manifest > "$REPORT/local.sha256"
excluded > "$REPORT/excluded.txt"
snapshot local
[ -s "$REPORT/local.sha256" ] || die "the local run wrote no outputs under: $OUTPUTS"
say "comparing $(wc -l < "$REPORT/local.sha256") files; excluded $(wc -l < "$REPORT/excluded.txt") (list: $REPORT/excluded.txt) matching '$EXCLUDE'"
[ "$EXCLUDE" = "$DEFAULT_EXCLUDE" ] && say "excluded because they record the run, not its result: $EXCLUDE_WHY"

say "SLURM run: ${SMK[*]} --profile $ROOT/profiles/slurm --latency-wait 5 ${EXTRA[*]:-}"
t2=$(date +%s.%N)
"${SMK[@]}" --profile "$ROOT/profiles/slurm" --latency-wait 5 "${EXTRA[@]}" > "$REPORT/slurm.log" 2>&1 \
  || { tail -30 "$REPORT/slurm.log"; die "SLURM run failed (log: $REPORT/slurm.log)"; }
t3=$(date +%s.%N)
manifest > "$REPORT/slurm.sha256"
snapshot slurm

say "SLURM jobs of the run:"
grep -oE 'SLURM jobid [0-9]+' "$REPORT/slurm.log" | awk '{print $3}' | sort -n | uniq | while read -r id; do
  scontrol show job "$id" 2>/dev/null | tr ' ' '\n' \
    | grep -E '^(JobId|JobName|JobState|ExitCode|RunTime|NumCPUs|MinMemoryNode|NodeList)=' \
    | paste -sd' ' || echo "JobId=$id (no longer known to slurmctld)"
done | tee "$REPORT/jobs.txt"
NJOBS=$(wc -l < "$REPORT/jobs.txt")
NDONE=$(grep -c 'JobState=COMPLETED' "$REPORT/jobs.txt" || true)

# ---------------------------------------------------------------- 4. compare
say "comparing outputs"
SAME=0
python - "$REPORT" <<'PY' || SAME=$?
import json, math, sys
from pathlib import Path
rep = Path(sys.argv[1])
def load(name):
    out = {}
    for line in (rep / f"{name}.sha256").read_text().splitlines():
        digest, path = line.split(maxsplit=1)
        out[path.strip()] = digest
    return out
a, b = load("local"), load("slurm")
bad = 0
for path in sorted(set(a) | set(b)):
    if path not in a or path not in b:
        print(f"  ONLY IN {'local' if path in a else 'slurm'}: {path}"); bad += 1; continue
    if a[path] == b[path]:
        continue
    if not path.endswith(".json"):
        print(f"  DIFFERS: {path}"); bad += 1; continue
    ja = json.loads((rep / "local" / path).read_text()); jb = json.loads((rep / "slurm" / path).read_text())
    diffs = []
    def walk(x, y, key):
        if isinstance(x, dict) and isinstance(y, dict):
            for k in sorted(set(x) | set(y)):
                walk(x.get(k), y.get(k), f"{key}.{k}")
        elif isinstance(x, list) and isinstance(y, list) and len(x) == len(y):
            for i, (p, q) in enumerate(zip(x, y)):
                walk(p, q, f"{key}[{i}]")
        elif isinstance(x, (int, float)) and isinstance(y, (int, float)) and not isinstance(x, bool):
            if not math.isclose(x, y, rel_tol=1e-9, abs_tol=1e-12):
                diffs.append(f"{key}: {x} vs {y}")
        elif x != y:
            diffs.append(f"{key}: {x!r} vs {y!r}")
    walk(ja, jb, "")
    if diffs:
        bad += 1
        print(f"  DIFFERS: {path}"); [print(f"      {d}") for d in diffs[:20]]
    else:
        print(f"  same values, different bytes: {path}")
print(f"  {len(set(a) & set(b))} files in both runs, {len(a)} local, {len(b)} slurm, {bad} differ")
(rep / "compare.txt").write_text(f"differ={bad}\n")
sys.exit(1 if bad else 0)
PY

python - "$t0" "$t1" "$t2" "$t3" "$NJOBS" "$NDONE" <<'PY' | tee "$REPORT/summary.txt"
import sys
t0, t1, t2, t3 = map(float, sys.argv[1:5])
print(f"local run: {t1 - t0:.1f} s; SLURM run: {t3 - t2:.1f} s; SLURM jobs: {sys.argv[5]}, COMPLETED: {sys.argv[6]}")
PY
say "report in $REPORT (versions.txt, sinfo.txt, jobs.txt, *.sha256, local.log, slurm.log)"
[ "$SAME" = 0 ] && say "OK: SLURM and local outputs agree" || die "SLURM and local outputs differ"
