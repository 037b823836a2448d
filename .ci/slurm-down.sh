#!/usr/bin/env bash
# Stops the one-node Slurm that .ci/slurm-up.sh started: slurmd, slurmctld, munged, each by the
# pid in its pid file (never by name: other processes on the machine are not ours to stop).
# Idempotent: a missing pid file or a dead pid is not an error.
set -euo pipefail

stop() {
    local pidfile="$1" prog="$2" pid i
    if [ ! -s "$pidfile" ]; then
        echo "slurm-down: $prog not running (no $pidfile)"
        return 0
    fi
    pid="$(cat "$pidfile")"
    # Only a live process of the expected program: a stale pid may have been reused.
    if [ ! -d "/proc/$pid" ] || [ "$(cat "/proc/$pid/comm" 2>/dev/null)" != "$prog" ]; then
        echo "slurm-down: $prog not running (stale $pidfile)"
        rm -f "$pidfile"
        return 0
    fi
    kill -TERM "$pid"
    for i in $(seq 1 100); do
        [ -d "/proc/$pid" ] || break
        sleep 0.1
    done
    if [ -d "/proc/$pid" ]; then
        echo "slurm-down: $prog (pid $pid) still alive after 10 s, sending SIGKILL"
        kill -KILL "$pid" || true
    fi
    rm -f "$pidfile"
    echo "slurm-down: stopped $prog (pid $pid)"
}

stop /run/slurmd.pid slurmd
stop /run/slurmctld.pid slurmctld
stop /run/munge/munged.pid munged
