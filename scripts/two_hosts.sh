#!/usr/bin/env bash
# The lock-step graph across two network hosts on DDS, emulated by two network namespaces joined
# by a veth pair (benchmarks/two_hosts.py does the work; docs/two_hosts.md):
#   bash scripts/two_hosts.sh [--duration 0.25] [--delay-us 200 500] [--repeats 3] [--json]
# Needs root and the ip command (Debian: iproute2). The namespaces piezo-a-<pid>, piezo-b-<pid>
# are removed on every exit: by the Python module, and here again should it die by SIGKILL.
set -u
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd -P)"
PY="$ROOT/.venv/bin/python"
TAG="$$"

die() { echo "two_hosts: $*" >&2; exit 1; }
[[ -x "$PY" ]] || die "no .venv in $ROOT: run bash scripts/setup.sh first"
command -v ip >/dev/null 2>&1 || die "the ip command is missing (Debian: apt-get install iproute2)"
for a in "$@"; do
    [[ "$a" == --tag* ]] && die "--tag: this script names the namespaces itself (by its process id)"
done

cleanup() {
    local ns pid
    for ns in "piezo-a-$TAG" "piezo-b-$TAG"; do
        [[ -e "/run/netns/$ns" ]] || continue
        for pid in $(ip netns pids "$ns" 2>/dev/null); do
            kill -KILL "$pid" 2>/dev/null
        done
        ip netns del "$ns" 2>/dev/null
    done
    ip link del "pza$TAG" 2>/dev/null
    return 0
}
trap cleanup EXIT

cd "$ROOT" || exit 1
# In the background (so that a signal reaches this shell at once): SIGINT, SIGTERM and SIGHUP are
# passed on as SIGTERM, on which the module stops its nodes and removes the namespaces (exit 130).
"$PY" -m benchmarks.two_hosts --tag "$TAG" "$@" &
child=$!
trap 'kill -TERM "$child" 2>/dev/null' INT TERM HUP
while :; do
    wait "$child"
    rc=$?
    kill -0 "$child" 2>/dev/null || break
done
exit "$rc"
