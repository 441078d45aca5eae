"""`gaitopt site init DIR [--host NAME]...` and `gaitopt site check DIR`.

init makes a site directory: a private CA, one certificate per role (protocol/pki.py),
site.toml (protocol/site.py) and zenohd.json5, a zenohd router config with TLS, the same
access control as `gaitopt router --site DIR`, the admin space and the REST plugin off.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from protocol.transport import DEFAULT_LEASE_MS


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser("site", help="make or check a site: private CA, certificates, access control")
    ssub = p.add_subparsers(dest="site_command", required=True, metavar="SUBCOMMAND")
    i = ssub.add_parser("init", help="make a site directory (CA, certificates, site.toml, zenohd.json5)",
                        description="Writes DIR (mode 700) with ca.pem/ca.key and coordinator, "
                                    "router, worker and admin certificates (keys mode 600).")
    i.add_argument("dir", type=Path, metavar="DIR")
    i.add_argument("--host", action="append", default=[], metavar="NAME",
                   help="DNS name or IP address the coordinator/router is reached at (repeatable; "
                        "localhost and 127.0.0.1 are always included)")
    i.add_argument("--name", default="gaitopt", help="a label for the site (default gaitopt)")
    i.set_defaults(func=_init)
    c = ssub.add_parser("check", help="check a site directory (files, key permissions, expiry)")
    c.add_argument("dir", type=Path, metavar="DIR")
    c.set_defaults(func=_check)


def zenohd_config(site_dir: Path, listen: str = "tls/[::]:7447") -> dict:
    """A zenohd router config for the site (TLS, access control, no admin space, no REST)."""
    from protocol import site as site_mod
    d = Path(site_dir)
    return {
        "mode": "router",
        "listen": {"endpoints": [listen]},
        "connect": {"endpoints": []},
        "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": True}},
        "transport": {"link": {
            "tx": {"lease": DEFAULT_LEASE_MS, "keep_alive": 4},
            "tls": {"root_ca_certificate": str(d / "ca.pem"),
                    "listen_certificate": str(d / "router.pem"), "listen_private_key": str(d / "router.key"),
                    "connect_certificate": str(d / "router.pem"), "connect_private_key": str(d / "router.key"),
                    "enable_mtls": True, "verify_name_on_connect": True},
        }},
        "access_control": site_mod.access_control("router"),
        "adminspace": {"enabled": False},
        "plugins": {},
    }


def zenohd_text(site_dir: Path) -> str:
    return ("// zenohd router for a gaitopt site: TLS with mutual certificates, access control by\n"
            "// certificate common name (default deny), no admin space, no REST plugin.\n"
            "// Made by `gaitopt site init`; run: zenohd -c zenohd.json5 --no-multicast-scouting\n"
            + json.dumps(zenohd_config(site_dir), indent=1) + "\n")


def _init(args: argparse.Namespace) -> int:
    from protocol import pki
    from protocol import site as site_mod
    try:
        pki.make_site_pki(args.dir, args.host)
    except pki.PKIError as exc:
        raise site_mod.SiteError(str(exc)) from None
    site_mod.write_site_file(args.dir, args.name)
    (args.dir / "zenohd.json5").write_text(zenohd_text(args.dir.resolve()))
    site = site_mod.load_site(args.dir)
    for role in pki.ROLES:
        site.check(role)
    d = site.dir
    print(f"site {d}: CA and certificates for {', '.join(pki.ROLES)} "
          f"(coordinator/router names: localhost, 127.0.0.1{''.join(', ' + h for h in args.host)})\n"
          f"  coordinator host: {d}/{{site.toml,ca.pem,coordinator.pem,coordinator.key}}\n"
          f"  worker hosts:     {d}/{{site.toml,ca.pem,worker.pem,worker.key}}\n"
          f"  status (people):  {d}/{{site.toml,ca.pem,admin.pem,admin.key}}\n"
          f"  keep {d}/ca.key offline: it can make new certificates")
    return 0


def _check(args: argparse.Namespace) -> int:
    import subprocess

    from protocol import pki
    from protocol import site as site_mod
    site = site_mod.load_site(args.dir)
    bad = 0
    for role in pki.ROLES:
        try:
            site.check(role)
        except site_mod.SiteError as exc:
            print(f"{role:<12} not usable: {exc}")
            bad += 1
            continue
        pem = site.cert(role)[0]
        out = subprocess.run(["openssl", "x509", "-in", str(pem), "-noout", "-subject", "-enddate",
                              "-checkend", str(30 * 86400)], capture_output=True, text=True)
        note = "" if out.returncode == 0 else "   (expires within 30 days)"
        print(f"{role:<12} {' '.join(out.stdout.split())}{note}")
    if bad:
        print(f"{bad} role(s) not usable here (fine on a host that does not run them)", file=sys.stderr)
    return 0
