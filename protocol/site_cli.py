"""`gaitopt site init DIR [--host NAME]... [--password-auth]`, `site add-worker DIR NAME
[--rotate]`, `site revoke DIR NAME`, `site check DIR`.

init makes a site directory: a private CA, one certificate per role (protocol/pki.py),
site.toml (protocol/site.py), workers.toml (protocol/credentials.py: the shared worker
credential) and zenohd.json5, a zenohd router config with TLS, the same access control as
`gaitopt router --site DIR`, the admin space and the REST plugin off. add-worker issues a
worker certificate of its own in DIR/workers/NAME/ (a site directory for that one worker
host); revoke records a credential as revoked. Both rewrite workers.toml (and with
password_auth passwords.txt) and zenohd.json5, whose access control admits exactly the
credentials not revoked.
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
    i.add_argument("--password-auth", action="store_true",
                   help="zenoh user-password authentication as a second factor (ROLE.password "
                        "files, passwords.txt for the coordinator and routers)")
    i.set_defaults(func=_init)
    a = ssub.add_parser("add-worker", help="issue a worker certificate of its own (DIR/workers/NAME/)",
                        description="Issues the certificate gaitopt-worker-NAME.K signed by DIR/ca.key "
                                    "into DIR/workers/NAME/ (mode 700, files 600: a site directory for "
                                    "that worker host alone), records it in DIR/workers.toml and "
                                    "rewrites DIR/zenohd.json5. Copy workers.toml (and passwords.txt) "
                                    "to the coordinator and router hosts and restart them.")
    a.add_argument("dir", type=Path, metavar="DIR")
    a.add_argument("name", metavar="NAME", help="the worker host's name: 1-32 of a-z, 0-9, '-'")
    a.add_argument("--rotate", action="store_true",
                   help="NAME has a valid credential: revoke it and issue a new one")
    a.set_defaults(func=_add_worker)
    r = ssub.add_parser("revoke", help="revoke a worker credential (NAME, or 'shared' for site init's)",
                        description="Records NAME's credential as revoked in DIR/workers.toml, removes its "
                                    "user from passwords.txt and rewrites zenohd.json5. A coordinator or "
                                    "router (re)started with the site refuses it.")
    r.add_argument("dir", type=Path, metavar="DIR")
    r.add_argument("name", metavar="NAME")
    r.add_argument("--reason", default="", help="a note kept in workers.toml (one line)")
    r.set_defaults(func=_revoke)
    c = ssub.add_parser("check", help="check a site directory (files, key permissions, expiry)")
    c.add_argument("dir", type=Path, metavar="DIR")
    c.set_defaults(func=_check)


def zenohd_config(site_dir: Path, listen: str = "tls/[::]:7447", site=None) -> dict:
    """A zenohd router config for the site (TLS, access control, no admin space, no REST);
    ``site`` (loaded): its admitted workers and, with password_auth, the router's user and
    the dictionary (the file then holds a password: it is written mode 600)."""
    from protocol import site as site_mod
    d = Path(site_dir)
    workers = site.admitted_workers() if site is not None else (pki_cn_worker(),)
    pwd = bool(site is not None and site.config.password_auth)
    conf = {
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
        "access_control": site_mod.access_control("router", workers, pwd),
        "adminspace": {"enabled": False},
        "plugins": {},
    }
    if pwd:
        user, password = site.credentials("router")
        conf["transport"]["auth"] = {"usrpwd": {"user": user, "password": password,
                                                "dictionary_file": str(d / "passwords.txt")}}
    return conf


def pki_cn_worker() -> str:
    from protocol.pki import COMMON_NAMES
    return COMMON_NAMES["worker"]


def zenohd_text(site_dir: Path, site=None) -> str:
    return ("// zenohd router for a gaitopt site: TLS with mutual certificates, access control by\n"
            "// certificate common name (default deny), no admin space, no REST plugin.\n"
            "// Made by `gaitopt site init`; run: zenohd -c zenohd.json5 --no-multicast-scouting\n"
            + json.dumps(zenohd_config(site_dir, site=site), indent=1) + "\n")


def write_zenohd(site) -> Path:
    """DIR/zenohd.json5 for the loaded ``site`` (mode 600: it may hold the router's password)."""
    from protocol.credentials import write_private
    p = site.dir / "zenohd.json5"
    write_private(p, zenohd_text(site.dir, site))
    return p


def _init(args: argparse.Namespace) -> int:
    from protocol import pki
    from protocol import site as site_mod
    try:
        pki.make_site_pki(args.dir, args.host)
    except pki.PKIError as exc:
        raise site_mod.SiteError(str(exc)) from None
    from protocol import credentials as cr
    site_mod.write_site_file(args.dir, args.name,
                             site_mod.SiteConfig(name=args.name, password_auth=args.password_auth))
    facts = pki.certificate_facts(args.dir / "worker.pem")
    shared = cr.WorkerCredential(name=cr.SHARED, common_name=cr.SHARED_CN, issued=_now(),
                                 serial=facts["serial"], sha256=facts["sha256"])
    cr.write_private(args.dir / cr.REGISTRY_FILE, cr.registry_text(cr.WorkerRegistry((shared,))))
    if args.password_auth:
        lines = []
        for role in pki.ROLES:
            lines.append(cr.new_password_line(pki.COMMON_NAMES[role]))
            cr.write_private(args.dir / f"{role}.password", lines[-1] + "\n")
        cr.write_private(args.dir / cr.DICTIONARY_FILE, "\n".join(lines) + "\n")
    site = site_mod.load_site(args.dir)
    write_zenohd(site)
    for role in pki.ROLES:
        site.check(role)
    d = site.dir
    print(f"site {d}: CA and certificates for {', '.join(pki.ROLES)} "
          f"(coordinator/router names: localhost, 127.0.0.1{''.join(', ' + h for h in args.host)})\n"
          f"  coordinator host: {d}/{{site.toml,ca.pem,workers.toml,coordinator.*{',passwords.txt' if args.password_auth else ''}}}\n"
          f"  worker hosts:     one credential each: `gaitopt site add-worker {d} NAME`\n"
          f"                    (or the shared one: {d}/{{site.toml,ca.pem,worker.*}})\n"
          f"  status (people):  {d}/{{site.toml,ca.pem,admin.*}}\n"
          f"  keep {d}/ca.key offline: it can make new certificates")
    return 0


def _now() -> str:
    import time
    return time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())


def add_worker(site_dir: Path, name: str, rotate: bool = False):
    """Issue NAME's own credential (module doc); returns (its WorkerCredential, its directory,
    the revoked predecessor or None). SiteError for a bad name, an existing valid credential
    without ``rotate``, a missing CA key."""
    import dataclasses
    import os
    import shutil

    from protocol import credentials as cr
    from protocol import pki
    from protocol import site as site_mod
    site = site_mod.load_site(site_dir)
    try:
        cr.check_name(name)
    except cr.CredentialError as exc:
        raise site_mod.SiteError(str(exc)) from None
    if name == cr.SHARED:
        raise site_mod.SiteError(f"{name!r} is not a worker name: it is reserved for the shared worker "
                                 f"certificate of `site init` (pick another name)")
    reg = site.registry
    current = reg.active(name)
    if current is not None and not rotate:
        raise site_mod.SiteError(f"worker {name} already has a valid credential ({current.common_name}, "
                                 f"issued {current.issued}): pass --rotate to replace it, or revoke it first")
    if not (site.dir / "ca.key").is_file():
        raise site_mod.SiteError(f"{site.dir / 'ca.key'} is not there (kept offline?): issuing a worker "
                                 f"certificate needs the CA key; run this where ca.key is")
    cn = reg.next_common_name(name)
    out = site.dir / "workers" / name
    old = os.umask(0o077)
    try:
        (site.dir / "workers").mkdir(exist_ok=True)
        os.chmod(site.dir / "workers", 0o700)
        if out.exists():
            shutil.rmtree(out)
        try:
            pki.issue_worker(site.dir, out, cn)
        except pki.PKIError as exc:
            raise site_mod.SiteError(str(exc)) from None
        shutil.copyfile(site.dir / site.config.ca_certificate, out / "ca.pem")
        cfg = dataclasses.replace(site.config, ca_certificate="ca.pem")
        site_mod.write_site_file(out, site.config.name, cfg)
        for f in (out / "ca.pem", out / site_mod.SITE_FILE):
            os.chmod(f, 0o600)
    finally:
        os.umask(old)
    facts = pki.certificate_facts(out / "worker.pem")
    now = _now()
    creds = list(reg.credentials)
    if current is not None:
        creds[creds.index(current)] = dataclasses.replace(current, revoked=now, reason="rotated")
    new = cr.WorkerCredential(name=name, common_name=cn, issued=now, serial=facts["serial"],
                              sha256=facts["sha256"])
    creds.append(new)
    if site.config.password_auth:
        line = cr.new_password_line(cn)
        cr.write_private(out / "worker.password", line + "\n")
        if current is not None:
            cr.dictionary_remove(site.dictionary, current.common_name)
        cr.dictionary_set(site.dictionary, line)
    cr.write_private(site.dir / cr.REGISTRY_FILE, cr.registry_text(cr.WorkerRegistry(tuple(creds))))
    site = site_mod.load_site(site.dir)
    write_zenohd(site)
    site_mod.load_site(out).check("worker")
    return new, out, current


def revoke(site_dir: Path, name: str, reason: str = ""):
    """Record NAME's valid credential as revoked (module doc); returns it, revoked."""
    import dataclasses

    from protocol import credentials as cr
    from protocol import site as site_mod
    site = site_mod.load_site(site_dir)
    reg = site.registry
    current = reg.active(name)
    if current is None:
        done = [c for c in reg.credentials if c.name == name]
        if done:
            raise site_mod.SiteError(f"{site.dir / cr.REGISTRY_FILE}: {name} has no valid credential: "
                                     f"{done[-1].common_name} was revoked at {done[-1].revoked}")
        known = sorted({c.name for c in reg.credentials})
        raise site_mod.SiteError(f"{site.dir / cr.REGISTRY_FILE}: no valid credential named {name!r} "
                                 f"(credentials: {', '.join(known) or 'none'}; revoked ones stay listed)")
    if len(reason) > cr.MAX_REASON or "\n" in reason:
        raise site_mod.SiteError(f"--reason: at most {cr.MAX_REASON} characters on one line")
    done = dataclasses.replace(current, revoked=_now(), reason=reason)
    creds = [done if c is current else c for c in reg.credentials]
    cr.write_private(site.dir / cr.REGISTRY_FILE, cr.registry_text(cr.WorkerRegistry(tuple(creds))))
    if site.config.password_auth:
        cr.dictionary_remove(site.dictionary, current.common_name)
    write_zenohd(site_mod.load_site(site.dir))
    return done


def _add_worker(args: argparse.Namespace) -> int:
    new, out, old = add_worker(args.dir, args.name, args.rotate)
    d = out.parent.parent
    print(f"worker {new.name}: certificate {new.common_name} (serial {new.serial}) in {out}\n"
          + (f"  revoked the previous credential {old.common_name}\n" if old else "")
          + f"  copy {out}/ to the worker host as its site directory (e.g. /etc/gaitopt/site, "
            f"mode 700, files 600)\n"
          f"  copy {d}/workers.toml{' and passwords.txt' if (out / 'worker.password').exists() else ''} "
          f"to the coordinator (and {d}/zenohd.json5 to any router) and restart them")
    return 0


def _revoke(args: argparse.Namespace) -> int:
    done = revoke(args.dir, args.name, args.reason)
    d = args.dir.resolve()
    print(f"revoked {done.name} ({done.common_name}, serial {done.serial or '?'}) at {done.revoked}\n"
          f"  copy {d}/workers.toml (and passwords.txt, zenohd.json5) to the coordinator and router "
          f"hosts and restart them: until then they still admit it")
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
    reg = site.registry
    if reg.path is None:
        print("no workers.toml here (a worker host's directory, or a site made before per-worker "
              "credentials): the shared worker credential only")
        return 0
    print(f"worker credentials, {reg.path}:")
    for c in reg.credentials:
        state = f"REVOKED {c.revoked}{' (' + c.reason + ')' if c.reason else ''}" if c.revoked else "valid"
        print(f"  {c.name:<20} {c.common_name:<36} {state}")
    print(f"  admitted by the access control: {', '.join(site.admitted_workers()) or 'none'}")
    if bad:
        print(f"{bad} role(s) not usable here (fine on a host that does not run them)", file=sys.stderr)
    return 0
