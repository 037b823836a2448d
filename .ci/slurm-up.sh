#!/usr/bin/env bash
# Starts a one-node Slurm (munged, slurmctld, slurmd) on this machine for the Slurm backend's
# tests: installs Debian's packages if missing, writes /etc/slurm/slurm.conf for `hostname -s`,
# starts the daemons directly (CI has no systemd) and waits until `sinfo` shows the node idle.
# Idempotent: a daemon whose pid file names a live process is left alone. Needs root.
# Stop with .ci/slurm-down.sh. See docs/cluster.md.
set -euo pipefail

timeout_s="${SLURM_UP_TIMEOUT:-60}"
conf=/etc/slurm/slurm.conf
node="$(hostname -s)"
cpus="$(nproc)"

die() { echo "slurm-up: $*" >&2; exit 1; }
[ "$(id -u)" = 0 ] || die "must run as root (it installs packages and starts daemons)"

# A pid file naming a live process of the expected program means the daemon is up.
alive() {
    local pidfile="$1" prog="$2" pid
    [ -s "$pidfile" ] || return 1
    pid="$(cat "$pidfile")"
    [ -d "/proc/$pid" ] && [ "$(cat "/proc/$pid/comm" 2>/dev/null)" = "$prog" ]
}

if ! command -v slurmctld >/dev/null 2>&1 || ! command -v slurmd >/dev/null 2>&1 \
    || ! command -v sbatch >/dev/null 2>&1 || ! command -v munged >/dev/null 2>&1; then
    echo "slurm-up: installing slurmctld slurmd slurm-client munge"
    apt-get update -qq
    # The post-install scripts try to start services and fail without systemd: harmless, the
    # daemons are started below. The exit status is checked by looking for the binaries.
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
        slurmctld slurmd slurm-client munge >/dev/null || true
    for b in slurmctld slurmd sbatch squeue scancel sinfo munged; do
        command -v "$b" >/dev/null 2>&1 || die "apt-get did not install $b (see apt-get's output above)"
    done
fi

mkdir -p /etc/slurm /run/munge /var/spool/slurmctld /var/spool/slurmd /var/log/slurm
chown munge:munge /run/munge
[ -s /etc/munge/munge.key ] || die "/etc/munge/munge.key is missing (the munge package creates it; reinstall munge)"

# The node name must be this machine's short host name, so the file is generated here.
new_conf="$(cat <<CONF
# Written by .ci/slurm-up.sh: a one-node Slurm for pireward's tests.
ClusterName=ci
SlurmctldHost=localhost
SlurmUser=root
AuthType=auth/munge
ProctrackType=proctrack/linuxproc
TaskPlugin=task/none
JobAcctGatherType=jobacct_gather/none
AccountingStorageType=accounting_storage/none
SelectType=select/cons_tres
SelectTypeParameters=CR_CPU
ReturnToService=2
StateSaveLocation=/var/spool/slurmctld
SlurmdSpoolDir=/var/spool/slurmd
SlurmctldPidFile=/run/slurmctld.pid
SlurmdPidFile=/run/slurmd.pid
SlurmctldLogFile=/var/log/slurm/slurmctld.log
SlurmdLogFile=/var/log/slurm/slurmd.log
MpiDefault=none
# Short waits so that the tests of requeue and cancellation stay quick.
KillWait=10
MinJobAge=30
NodeName=$node NodeAddr=127.0.0.1 CPUs=$cpus State=UNKNOWN
PartitionName=debug Nodes=$node Default=YES MaxTime=INFINITE State=UP OverSubscribe=FORCE
CONF
)"
if [ ! -f "$conf" ] || [ "$(cat "$conf")" != "$new_conf" ]; then
    if alive /run/slurmctld.pid slurmctld || alive /run/slurmd.pid slurmd; then
        die "$conf differs from the one this script writes while Slurm is running: run .ci/slurm-down.sh first"
    fi
    printf '%s\n' "$new_conf" >"$conf"
fi

if alive /run/munge/munged.pid munged; then
    echo "slurm-up: munged already running (pid $(cat /run/munge/munged.pid))"
else
    runuser -u munge -- munged || die "munged did not start (see /var/log/munge/munged.log)"
fi
if alive /run/slurmctld.pid slurmctld; then
    echo "slurm-up: slurmctld already running (pid $(cat /run/slurmctld.pid))"
else
    slurmctld || die "slurmctld did not start (see /var/log/slurm/slurmctld.log)"
fi
if alive /run/slurmd.pid slurmd; then
    echo "slurm-up: slurmd already running (pid $(cat /run/slurmd.pid))"
else
    slurmd || die "slurmd did not start (see /var/log/slurm/slurmd.log)"
fi

# Wait for the node to register as idle (or mixed/allocated, if jobs of an earlier start run).
deadline=$((SECONDS + timeout_s))
while :; do
    state="$(sinfo -h -n "$node" -o '%T' 2>/dev/null | head -n1 || true)"
    case "$state" in
        idle* | mixed* | allocated*) break ;;
    esac
    if [ "$SECONDS" -ge "$deadline" ]; then
        echo "slurm-up: node $node not idle after ${timeout_s}s (state: '${state:-no answer from slurmctld}')" >&2
        tail -n 20 /var/log/slurm/slurmctld.log /var/log/slurm/slurmd.log >&2 || true
        exit 1
    fi
    sleep 1
done
# A node that was down (from an earlier unclean stop) is resumed above by ReturnToService=2.
echo "slurm-up: node $node is $state (sinfo):"
sinfo
