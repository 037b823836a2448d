#!/usr/bin/env bash
# Usage: bench/window.sh SECONDS CMD [ARGS...]   (docs/performance.md)
# Pauses (SIGSTOP) every cargo/rustc/linker/pireward/python process that is not a descendant of
# this script, runs CMD pinned to vCPU 0, then resumes (SIGCONT) them. The pause is undone after
# at most SECONDS even if CMD hangs or this script is killed with SIGTERM/SIGINT.
set -u
limit=$1; shift
self=$$
lock=/tmp/bench-window.lock
exec 9>"$lock"
flock 9   # one benchmark window at a time
is_desc() { local p=$1; while [ "$p" -gt 1 ]; do [ "$p" = "$self" ] && return 0; p=$(ps -o ppid= -p "$p" 2>/dev/null | tr -d ' '); [ -z "$p" ] && return 1; done; return 1; }
stopped=()
for pid in $(pgrep -f 'cargo|rustc|/ld|cc1|collect2|pireward|python|qemu' ); do
  [ "$pid" = "$self" ] && continue
  is_desc "$pid" && continue
  kill -STOP "$pid" 2>/dev/null && stopped+=("$pid")
done
resume() { for pid in "${stopped[@]}"; do kill -CONT "$pid" 2>/dev/null; done; }
trap resume EXIT INT TERM
timeout "$limit" taskset -c 0 "$@"
rc=$?
exit $rc
