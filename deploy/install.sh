#!/usr/bin/env bash
# Install gaitopt as systemd services on this host (run as root, from a checkout).
#
#   deploy/install.sh --coordinator              # this host runs the optimizer
#   deploy/install.sh --worker coord.example.org # this host's CPUs work for that coordinator
#   deploy/install.sh --router                   # this host runs zenohd (built by deploy/zenohd/build.sh)
#   deploy/install.sh --units-only DIR           # only write the unit files (paths filled in) to DIR
#   deploy/install.sh --uninstall [--purge]      # stop + remove units, code, venv, zenohd binary;
#                                                # --purge: also runs, config, users
# Paths (defaults): --prefix /opt/gaitopt --state-dir /var/lib/gaitopt --cache-dir
#   /var/cache/gaitopt --etc-dir /etc/gaitopt --zenohd-bin /usr/local/bin/zenohd
#   --python /usr/bin/python3 (the venv's interpreter: one the gaitopt user can run, so not
#   one under root's home such as a pyenv's) --user gaitopt --unit-dir /etc/systemd/system
#
# Roles can be combined. What it does, each step idempotent (safe to run again to upgrade):
#   1. system user and group `gaitopt` (and `zenohd` with --router), no login shell;
#   2. directories: PREFIX (code + venv), STATE (runs), CACHE (numba's compiled kernels), ETC;
#   3. the code: a copy of this checkout in PREFIX/src (replaced whole), PREFIX/.venv with
#      gaitopt installed from it (pip, from PyPI);
#   4. ETC/run.toml from deploy/quick.toml if there is none (an existing one is never touched);
#      the site ETC/site (TLS certificates of `gaitopt site init`, copied there by the admin:
#      README "Site administration") is given to the service user, keys 0600; the units use
#      it by default (plain TCP only as an explicit opt-in in ETC/*.env, see the units);
#   5. unit files into /etc/systemd/system, `systemctl daemon-reload`, enable + start the roles
#      (with --no-start: enable only).
# Upgrade (README "Running on several hosts"): stop the units, run this again, start them:
# the coordinator resumes its run from the last checkpoint.
set -euo pipefail
repo="$(cd "$(dirname "$0")/.." && pwd)"

prefix=/opt/gaitopt state=/var/lib/gaitopt cache=/var/cache/gaitopt etc=/etc/gaitopt
unitdir=/etc/systemd/system zenohd_bin=/usr/local/bin/zenohd
units_only="" coordinator=0 router=0 start=1 workers=() python="" uninstall=0 purge=0 user=gaitopt

usage() { awk 'NR > 1 && /^#/ { sub(/^# ?/, ""); print; next } NR > 1 { exit }' "$0"; exit "${1:-0}"; }
die() { echo "deploy/install.sh: $*" >&2; exit 2; }
while [ $# -gt 0 ]; do
    case "$1" in
        --coordinator) coordinator=1 ;;
        --worker) [ $# -ge 2 ] || die "--worker needs the coordinator's (or router's) host name"
                  workers+=("$2"); shift ;;
        --router) router=1 ;;
        --no-start) start=0 ;;
        --uninstall) uninstall=1 ;;
        --purge) purge=1 ;;
        --units-only) [ $# -ge 2 ] || die "--units-only needs a directory"; units_only="$2"; shift ;;
        --prefix) prefix="$2"; shift ;;
        --state-dir) state="$2"; shift ;;
        --cache-dir) cache="$2"; shift ;;
        --etc-dir) etc="$2"; shift ;;
        --zenohd-bin) zenohd_bin="$2"; shift ;;
        --python) python="$2"; shift ;;
        --user) user="$2"; shift ;;
        --unit-dir) unitdir="$2"; shift ;;
        -h|--help) usage 0 ;;
        *) echo "deploy/install.sh: unknown option $1" >&2; usage 2 ;;
    esac
    shift
done
for w in "${workers[@]}"; do
    [[ "$w" =~ ^[A-Za-z0-9.-]+$ ]] || die "--worker $w: give a host name or IPv4 address (the port is GAITOPT_PORT in $etc/worker.env)"
done

# The units as shipped name the default paths; fill in the ones chosen here.
render() {  # render UNIT_FILE > OUT
    sed -e "s#/opt/gaitopt#$prefix#g" -e "s#/var/lib/gaitopt#$state#g" \
        -e "s#/var/cache/gaitopt#$cache#g" -e "s#/etc/gaitopt#$etc#g" \
        -e "s#/usr/local/bin/zenohd#$zenohd_bin#g" \
        -e "s#^User=gaitopt\$#User=$user#" -e "s#^Group=gaitopt\$#Group=$user#" "$1"
}
write_units() {  # write_units DIR
    mkdir -p "$1"
    render "$repo/deploy/systemd/gaitopt-coordinator.service" > "$1/gaitopt-coordinator.service"
    render "$repo/deploy/systemd/gaitopt-worker@.service" > "$1/gaitopt-worker@.service"
    render "$repo/deploy/zenohd/zenohd.service" > "$1/zenohd.service"
}

if [ -n "$units_only" ]; then
    write_units "$units_only"
    echo "unit files written to $units_only" >&2
    exit 0
fi

[ "$(id -u)" -eq 0 ] || die "run as root (it adds a system user, writes $prefix, $state and $unitdir)"

if [ $uninstall -eq 1 ]; then
    had_router=0; [ -f "$unitdir/zenohd.service" ] && had_router=1
    if [ -d /run/systemd/system ] && [ "$unitdir" = /etc/systemd/system ]; then
        systemctl disable --now gaitopt-coordinator.service 2>/dev/null || true
        [ $had_router -eq 1 ] && { systemctl disable --now zenohd.service 2>/dev/null || true; }
        for u in $(systemctl list-units --all --plain --no-legend 'gaitopt-worker@*' | awk '{print $1}'); do
            systemctl disable --now "$u" || true
        done
    fi
    rm -f "$unitdir/gaitopt-coordinator.service" "$unitdir/gaitopt-worker@.service" "$unitdir/zenohd.service"
    if [ -d /run/systemd/system ] && [ "$unitdir" = /etc/systemd/system ]; then systemctl daemon-reload; fi
    rm -rf "$prefix"
    [ $had_router -eq 1 ] && rm -f "$zenohd_bin"  # only the zenohd that --router installed
    if [ $purge -eq 1 ]; then
        rm -rf "$state" "$cache" "$etc"
        getent passwd "$user" >/dev/null && userdel "$user"
        if [ $had_router -eq 1 ]; then
            rm -rf /etc/zenohd /var/lib/zenohd
            getent passwd zenohd >/dev/null && userdel zenohd
        fi
        echo "removed gaitopt: code, venv, units, runs ($state), config ($etc), user $user" >&2
    else
        echo "removed gaitopt's code, venv and units; kept runs in $state and config in $etc (--purge removes them)" >&2
    fi
    exit 0
fi
[ $coordinator -eq 1 ] || [ $router -eq 1 ] || [ ${#workers[@]} -gt 0 ] \
    || die "nothing to do: give --coordinator, --worker HOST and/or --router (or --units-only DIR)"
if [ -z "$python" ]; then
    python=/usr/bin/python3
    [ -x "$python" ] || python=$(command -v python3 || true)
fi
[ -n "$python" ] && [ -x "$python" ] || die "python3 (>= 3.11, with venv) is needed: apt-get install python3-venv"
"$python" -c 'import sys, venv; sys.exit(sys.version_info < (3, 11))' \
    || die "$python is not Python >= 3.11 with the venv module (apt-get install python3-venv, or --python)"

echo "1. users" >&2
if ! getent passwd "$user" >/dev/null; then
    useradd --system --user-group --home-dir "$state" --no-create-home --shell /usr/sbin/nologin "$user"
fi

echo "2. directories" >&2
install -d -m 0755 "$prefix" "$etc"
install -d -m 0750 -o "$user" -g "$user" "$state" "$cache"

echo "3. code and venv in $prefix" >&2
rm -rf "$prefix/src.new"
mkdir -p "$prefix/src.new"
tar -C "$repo" --exclude=./.venv --exclude=./runs --exclude=./.git --exclude='__pycache__' \
    --exclude='*.egg-info' -cf - . | tar -C "$prefix/src.new" -xf -
rm -rf "$prefix/src" && mv "$prefix/src.new" "$prefix/src"
if [ -x "$prefix/.venv/bin/python" ] && ! runuser -u "$user" -- "$prefix/.venv/bin/python" -c '' 2>/dev/null; then
    echo "   $prefix/.venv is not runnable by user $user: making it anew" >&2
    rm -rf "$prefix/.venv"
fi
[ -x "$prefix/.venv/bin/python" ] || "$python" -m venv "$prefix/.venv"
if ! { "$prefix/.venv/bin/python" -m pip install --upgrade pip \
       && "$prefix/.venv/bin/python" -m pip install --upgrade "$prefix/src"; } > "$prefix/install.log" 2>&1; then
    tail -n 30 "$prefix/install.log" >&2
    die "pip install into $prefix/.venv failed (log: $prefix/install.log)"
fi
# the services run as $user: check as them (an interpreter under a 0700 home fails here)
runuser -u "$user" -- "$prefix/.venv/bin/gaitopt" problems >/dev/null \
    || die "$prefix/.venv/bin/gaitopt does not run as user $user (interpreter: $python; try --python)"

echo "4. configuration in $etc" >&2
if [ $coordinator -eq 1 ] && [ ! -f "$etc/run.toml" ]; then
    install -m 0644 "$repo/deploy/quick.toml" "$etc/run.toml"
    # quick.toml listens on loopback only; the unit's --listen (or coordinator.env) decides
    sed -i 's#^listen = .*#listen = ["tls/0.0.0.0:7447"]#' "$etc/run.toml"
    echo "   wrote $etc/run.toml (from deploy/quick.toml): edit it before the first start" >&2
fi

if [ -d "$etc/site" ]; then
    # the services read their certificate and key as $user (a key others can read is refused)
    chown -R "$user:$user" "$etc/site"
    chmod 0700 "$etc/site"
    find "$etc/site" -name '*.key' -exec chmod 0600 {} +
    echo "   site $etc/site: owned by $user (TLS + access control for the units)" >&2
elif [ $coordinator -eq 1 ] || [ ${#workers[@]} -gt 0 ]; then
    echo "   no site in $etc/site: the units use TLS with it by default. Copy this host's role" >&2
    echo "   files of \`gaitopt site init\` there and run this again (README \"Site administration\")," >&2
    echo "   or opt in to plain TCP in $etc/coordinator.env / worker.env (see the units)" >&2
fi

if [ $router -eq 1 ]; then
    echo "   zenohd" >&2
    built="$("$repo/deploy/zenohd/build.sh" --path)" \
        || die "--router: zenohd is not built; run deploy/zenohd/build.sh first (or use \`gaitopt router\`)"
    install -m 0755 "$built" "$zenohd_bin"
    getent passwd zenohd >/dev/null \
        || useradd --system --user-group --home-dir /var/lib/zenohd --no-create-home --shell /usr/sbin/nologin zenohd
    install -d -m 0750 -o zenohd -g zenohd /var/lib/zenohd
    install -d -m 0755 /etc/zenohd
    # the secure config (TLS, router access control) made for the site in /etc/gaitopt/site;
    # the plain-TCP deploy/zenohd/zenohd.json5 only by hand, on a trusted network
    [ -f /etc/zenohd/zenohd.json5 ] || install -m 0644 "$repo/deploy/zenohd/zenohd-secure.json5" /etc/zenohd/zenohd.json5
fi

echo "5. systemd units in $unitdir" >&2
write_units "$unitdir"
if [ -d /run/systemd/system ] && [ "$unitdir" = /etc/systemd/system ]; then
    systemctl daemon-reload
    now=(); [ $start -eq 1 ] && now=(--now)
    [ $router -eq 1 ] && systemctl enable "${now[@]}" zenohd.service
    [ $coordinator -eq 1 ] && systemctl enable "${now[@]}" gaitopt-coordinator.service
    for w in "${workers[@]}"; do systemctl enable "${now[@]}" "gaitopt-worker@$w.service"; done
    echo "done. Watch the run: $prefix/.venv/bin/gaitopt status --site SITE_WITH_ADMIN_CERT --connect tls/COORDINATOR:7447" >&2
else
    echo "   units written, not enabled (systemd not running here, or --unit-dir elsewhere)" >&2
fi
