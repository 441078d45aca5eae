"""A private certificate authority for one gaitopt site, made with the ``openssl`` CLI.

Why the CLI and not a Python package: every host that runs gaitopt has OpenSSL (the zenoh
wheels link rustls, not OpenSSL, but the ``openssl`` tool is part of every Linux base
system), the few commands below are standard, and the project needs no new dependency for
something done once per site.

``make_site_pki(dir, hosts)`` writes, with umask 077 (keys 0600, the directory 0700):

    ca.pem, ca.key                  the site CA (keep ca.key offline once the site is made)
    coordinator.pem/.key            CN gaitopt-coordinator, SAN = localhost, 127.0.0.1, hosts
    router.pem/.key                 CN gaitopt-router, same SANs (a zenohd or `gaitopt router`)
    worker.pem/.key                 CN gaitopt-worker
    admin.pem/.key                  CN gaitopt-admin (status queries by people and scripts)

Keys are ECDSA P-256 (rustls, which zenoh uses, accepts them); certificates are X.509 v3
with subjectAltName and extendedKeyUsage serverAuth+clientAuth (zenoh's mutual TLS uses one
certificate for both ends of a link).
"""
from __future__ import annotations

import ipaddress
import os
import secrets
import shutil
import subprocess
from pathlib import Path
from typing import Sequence

ROLES = ("coordinator", "router", "worker", "admin")
COMMON_NAMES = {role: f"gaitopt-{role}" for role in ROLES}
SERVER_ROLES = ("coordinator", "router")  # the ones that listen and need the host names
CA_DAYS = 3650
LEAF_DAYS = 825


class PKIError(RuntimeError):
    """The certificates could not be made; the message says which step and why."""


def _openssl(args: Sequence[str], cwd: Path) -> None:
    exe = shutil.which("openssl")
    if exe is None:
        raise PKIError("the `openssl` command is not installed (apt-get install openssl)")
    proc = subprocess.run([exe, *args], cwd=str(cwd), capture_output=True, text=True, timeout=60)
    if proc.returncode != 0:
        raise PKIError(f"openssl {args[0]} failed: {proc.stderr.strip()[-400:]}")


def _san(hosts: Sequence[str]) -> str:
    out = []
    for h in dict.fromkeys(("localhost", "127.0.0.1", *hosts)):
        try:
            ipaddress.ip_address(h)
            out.append(f"IP:{h}")
        except ValueError:
            if not h or any(c in h for c in ",/ \n=") or len(h) > 253:
                raise PKIError(f"host name {h!r} cannot go into a certificate") from None
            out.append(f"DNS:{h}")
    return ",".join(out)


def make_site_pki(site_dir: Path, hosts: Sequence[str] = ()) -> list[Path]:
    """Make the CA and one certificate per role in ``site_dir`` (must not hold a CA yet);
    returns the files written."""
    site_dir = Path(site_dir)
    if (site_dir / "ca.key").exists() or (site_dir / "ca.pem").exists():
        raise PKIError(f"{site_dir} already holds a CA (ca.pem/ca.key): refusing to overwrite")
    san = _san(hosts)
    old = os.umask(0o077)
    try:
        site_dir.mkdir(parents=True, exist_ok=True)
        os.chmod(site_dir, 0o700)
        tag = secrets.token_hex(4)
        _openssl(["req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
                  "-nodes", "-keyout", "ca.key", "-out", "ca.pem", "-days", str(CA_DAYS),
                  "-subj", f"/CN=gaitopt-site-ca-{tag}",
                  "-addext", "basicConstraints=critical,CA:TRUE",
                  "-addext", "keyUsage=critical,keyCertSign,cRLSign"], site_dir)
        written = [site_dir / "ca.pem", site_dir / "ca.key"]
        for role in ROLES:
            _issue_leaf(site_dir, site_dir, role, COMMON_NAMES[role],
                        san if role in SERVER_ROLES else "DNS:" + COMMON_NAMES[role])
            written += [site_dir / f"{role}.pem", site_dir / f"{role}.key"]
        for p in written:
            os.chmod(p, 0o600 if p.suffix == ".key" else 0o644)
        return written
    finally:
        os.umask(old)


def _issue_leaf(ca_dir: Path, out_dir: Path, stem: str, common_name: str, san: str) -> None:
    """``out_dir/stem.key`` (a new P-256 key) and ``out_dir/stem.pem`` (CN ``common_name``,
    subjectAltName ``san``) signed by ``ca_dir``'s CA; the caller sets the umask."""
    ca_dir, out_dir = Path(ca_dir).resolve(), Path(out_dir).resolve()
    ext = out_dir / f".{stem}.ext"
    csr = out_dir / f".{stem}.csr"
    ext.write_text("basicConstraints=critical,CA:FALSE\n"
                   "keyUsage=critical,digitalSignature\n"
                   "extendedKeyUsage=serverAuth,clientAuth\n"
                   f"subjectAltName={san}\n")
    try:
        _openssl(["req", "-new", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
                  "-nodes", "-keyout", f"{stem}.key", "-out", csr.name,
                  "-subj", f"/CN={common_name}"], out_dir)
        _openssl(["x509", "-req", "-in", csr.name, "-CA", str(ca_dir / "ca.pem"),
                  "-CAkey", str(ca_dir / "ca.key"),
                  "-set_serial", str(int.from_bytes(secrets.token_bytes(15), "big")),
                  "-days", str(LEAF_DAYS), "-sha256", "-extfile", ext.name,
                  "-out", f"{stem}.pem"], out_dir)
    finally:
        for tmp in (ext, csr):
            tmp.unlink(missing_ok=True)


def issue_worker(site_dir: Path, out_dir: Path, common_name: str) -> tuple[Path, Path]:
    """A worker certificate of its own: ``out_dir/worker.pem`` and ``worker.key`` with CN
    ``common_name``, signed by the site CA (``site_dir/ca.key`` must be there). ``out_dir``
    is made mode 700, both files 600. Returns (pem, key)."""
    site_dir, out_dir = Path(site_dir), Path(out_dir)
    if not (site_dir / "ca.key").is_file():
        raise PKIError(f"{site_dir / 'ca.key'} is not there (kept offline?): issuing a worker "
                       f"certificate needs the CA key; run this where ca.key is")
    old = os.umask(0o077)
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        os.chmod(out_dir, 0o700)
        _issue_leaf(site_dir, out_dir, "worker", common_name, f"DNS:{common_name}")
        pem, key = out_dir / "worker.pem", out_dir / "worker.key"
        for f in (pem, key):
            os.chmod(f, 0o600)
        return pem, key
    finally:
        os.umask(old)


def certificate_facts(pem: Path) -> dict[str, str]:
    """{"subject_cn", "serial", "sha256", "not_after"} of a certificate (openssl x509)."""
    exe = shutil.which("openssl")
    if exe is None:
        raise PKIError("the `openssl` command is not installed (apt-get install openssl)")
    proc = subprocess.run([exe, "x509", "-in", str(pem), "-noout", "-subject", "-serial",
                           "-fingerprint", "-sha256", "-enddate", "-nameopt", "multiline"],
                          capture_output=True, text=True, timeout=60)
    if proc.returncode != 0:
        raise PKIError(f"openssl x509 {pem}: {proc.stderr.strip()[-300:]}")
    out = {}
    for line in proc.stdout.splitlines():
        line = line.strip()
        if line.startswith("commonName"):
            out["subject_cn"] = line.split("=", 1)[1].strip()
        elif line.startswith("serial="):
            out["serial"] = line.split("=", 1)[1].strip().lower()
        elif "Fingerprint=" in line:
            out["sha256"] = line.split("=", 1)[1].replace(":", "").strip().lower()
        elif line.startswith("notAfter="):
            out["not_after"] = line.split("=", 1)[1].strip()
    missing = {"subject_cn", "serial", "sha256", "not_after"} - set(out)
    if missing:
        raise PKIError(f"openssl x509 {pem}: no {', '.join(sorted(missing))} in its output")
    return out
