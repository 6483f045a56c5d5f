#!/usr/bin/env bash
# Run a command inside a private network namespace that has only loopback, with
# loopback-only DDS discovery and a random ROS_DOMAIN_ID (DESIGN.md §6, network rule).
#
#   scripts/ros_sandbox.sh COMMAND [ARG...]
#
# Order of attempts: `unshare -n` (root), `unshare -rn` (unprivileged user namespace),
# else only the loopback-only discovery settings, with a warning. The exit code is the
# command's. Inside the namespace SANDWICH_NETNS=1 is exported, and a nested call just
# runs its command.
set -euo pipefail

if [ "$#" -eq 0 ]; then
    echo "usage: $0 COMMAND [ARG...]" >&2
    exit 2
fi

export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export ROS_STATIC_PEERS=''
if [ -z "${ROS_DOMAIN_ID:-}" ]; then
    ROS_DOMAIN_ID=$((RANDOM % 101 + 1))
    export ROS_DOMAIN_ID
fi

if [ "${SANDWICH_NETNS:-}" = 1 ]; then
    exec "$@"
fi

ip_cmd=$(command -v ip || true)
for candidate in /usr/sbin/ip /sbin/ip /usr/bin/ip /bin/ip; do
    [ -n "$ip_cmd" ] && break
    [ -x "$candidate" ] && ip_cmd=$candidate
done

if [ -n "$ip_cmd" ] && command -v unshare >/dev/null 2>&1; then
    # Inner script: bring loopback up, then exec the command with its arguments intact
    # ("$@" of the inner sh are the outer arguments, passed after the `sh` $0 placeholder).
    inner="$(printf '%q' "$ip_cmd") link set lo up && exec \"\$@\""
    if [ "$(id -u)" -eq 0 ]; then
        modes=(-n -rn)
    else
        modes=(-rn)
    fi
    for mode in "${modes[@]}"; do
        if unshare "$mode" sh -c "$inner" sh true >/dev/null 2>&1; then
            export SANDWICH_NETNS=1
            exec unshare "$mode" sh -c "$inner" sh "$@"
        fi
    done
fi

echo "WARNING: ros_sandbox.sh: cannot create a private network namespace" \
    "(unshare -n / unshare -rn failed, or no 'ip');" \
    "running with loopback-only discovery only" \
    "(ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST, ROS_DOMAIN_ID=$ROS_DOMAIN_ID)." >&2
exec "$@"
