#!/usr/bin/env bash
# System tools some tests use, installed from Debian when missing and running as root
# (CI runs as root on a fresh machine). Without root they stay missing and the tests that
# need them say so in their skip reason.
#   iproute2 -> `ip netns` for tests/system/test_multihost.py (several hosts in network namespaces)
#   systemd  -> `systemd-analyze verify` for tests/system/test_systemd.py
set -euo pipefail
need=()
command -v ip >/dev/null || need+=(iproute2)
command -v systemd-analyze >/dev/null || need+=(systemd)
[ ${#need[@]} -eq 0 ] && exit 0
if [ "$(id -u)" -ne 0 ] || ! command -v apt-get >/dev/null; then
    echo "deploy/test-deps.sh: missing ${need[*]} (not root or no apt-get): the tests that need them will skip" >&2
    exit 0
fi
echo "installing ${need[*]} for the tests (apt-get) ..." >&2
log=$(mktemp)
if ! { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends "${need[@]}"; } >"$log" 2>&1; then
    tail -n 20 "$log" >&2
    echo "deploy/test-deps.sh: apt-get install ${need[*]} failed" >&2
    exit 1
fi
rm -f "$log"
