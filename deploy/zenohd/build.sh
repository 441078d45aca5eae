#!/usr/bin/env bash
# Build zenohd (the Eclipse Zenoh router) from its crates.io source with cargo, and cache
# the binary outside the repository. zenohd has no pip or Debian package; this is the way
# that works with only crates.io reachable. It takes a while, once: 14 min measured here on a
# 2-core machine that was busy with other work (the issue quoted ~5 min on an idle one).
#
#   deploy/zenohd/build.sh            # build if not cached; prints the binary's path
#   deploy/zenohd/build.sh --path     # print the cached binary's path, exit 1 if not built
#
# Cache: $GAITOPT_ZENOHD_CACHE, default ~/.cache/gaitopt/zenohd; the binary lands in
# <cache>/<version>/bin/zenohd (the tests and deploy/install.sh look there, and on PATH).
# Needs: cargo and rustc >= 1.75 (rustup, or Debian's `cargo` package), a C compiler.
set -euo pipefail
VERSION=1.10.2   # keep equal to the eclipse-zenoh version the Python side runs
cache="${GAITOPT_ZENOHD_CACHE:-${XDG_CACHE_HOME:-$HOME/.cache}/gaitopt/zenohd}"
root="$cache/$VERSION"
bin="$root/bin/zenohd"

have() { [ -x "$bin" ] && "$bin" --version 2>/dev/null | grep -q "$VERSION"; }

if [ "${1:-}" = "--path" ]; then
    if have; then echo "$bin"; exit 0; fi
    echo "zenohd $VERSION is not built (run deploy/zenohd/build.sh)" >&2
    exit 1
fi
if have; then echo "$bin"; exit 0; fi
if ! command -v cargo >/dev/null; then
    echo "deploy/zenohd/build.sh: cargo not found; install Rust (>= 1.75), e.g. apt-get install cargo" >&2
    exit 1
fi
mkdir -p "$root"
log="$cache/build-$VERSION.log"
echo "building zenohd $VERSION with cargo (log: $log); this takes several minutes ..." >&2
start=$(date +%s)
# --locked: the dependency versions zenohd's release pinned in its Cargo.lock
if ! cargo install zenohd --version "$VERSION" --locked --root "$root" >"$log" 2>&1; then
    tail -n 30 "$log" >&2
    echo "deploy/zenohd/build.sh: cargo install zenohd $VERSION failed (log: $log)" >&2
    exit 1
fi
echo "built in $(( $(date +%s) - start )) s" >&2
have || { echo "deploy/zenohd/build.sh: $bin does not report version $VERSION" >&2; exit 1; }
echo "$bin"
