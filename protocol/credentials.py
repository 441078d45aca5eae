"""A site's worker credentials: which worker certificates exist and which are revoked.

Every worker host can have a certificate of its own (`gaitopt site add-worker DIR NAME`), with
the common name ``gaitopt-worker-NAME.K`` (K = 1, 2, ...: a rotated credential gets a new
name, so the old certificate stays shut out). ``site init``'s one shared worker certificate
(CN ``gaitopt-worker``) is the credential named ``shared``. ``DIR/workers.toml`` lists them:

    format = 1
    [[worker]]
    name = "node1"
    common_name = "gaitopt-worker-node1.1"
    serial = "5a0c..."            # of the certificate (openssl x509 -serial)
    sha256 = "9f1e..."            # its fingerprint
    issued = "2026-12-16T07:40:00Z"
    revoked = ""                  # the UTC time of `gaitopt site revoke`, "" while valid
    reason = ""

The access control of the coordinator and of routers admits exactly the common names of the
credentials that are not revoked (``admitted``); zenoh matches them against the certificate a
link shows. There is no CRL: the certificate of a revoked worker still passes the TLS
handshake (it is signed by the site CA), but every message on that link is denied, and with
``password_auth`` its user is gone from the dictionary, so its session cannot open at all.
A site without workers.toml (made before this file existed) has the shared credential only.
"""
from __future__ import annotations

import dataclasses
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

REGISTRY_FILE = "workers.toml"
DICTIONARY_FILE = "passwords.txt"  # zenoh's usrpwd dictionary: "user:password" lines
FORMAT = 1
SHARED = "shared"  # the name of site init's shared worker credential
SHARED_CN = "gaitopt-worker"
CN_PREFIX = "gaitopt-worker-"
NAME_RE = re.compile(r"[a-z0-9][a-z0-9-]{0,31}")
TIME_RE = re.compile(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\dZ")
HEX_RE = re.compile(r"[0-9a-f]{0,128}")
MAX_REASON = 200


class CredentialError(ValueError):
    """workers.toml (or a worker name) is unusable; the message names the file, entry and key.
    (protocol.site turns it into a SiteError.)"""


@dataclass(frozen=True)
class WorkerCredential:
    """One [[worker]] entry of workers.toml."""

    name: str
    common_name: str
    issued: str
    serial: str = ""
    sha256: str = ""
    revoked: str = ""
    reason: str = ""

    @property
    def active(self) -> bool:
        return not self.revoked

    @property
    def generation(self) -> int:
        return 0 if self.name == SHARED else int(self.common_name.rsplit(".", 1)[1])


@dataclass(frozen=True)
class WorkerRegistry:
    """The loaded workers.toml (``path`` None: the file is not there, the default)."""

    credentials: tuple[WorkerCredential, ...] = field(default_factory=tuple)
    path: Path | None = None

    def admitted(self) -> tuple[str, ...]:
        """Common names the access control admits as workers, in file order."""
        return tuple(c.common_name for c in self.credentials if c.active)

    def active(self, name: str) -> WorkerCredential | None:
        return next((c for c in self.credentials if c.name == name and c.active), None)

    def next_common_name(self, name: str) -> str:
        gens = [c.generation for c in self.credentials if c.name == name]
        return f"{CN_PREFIX}{name}.{max(gens, default=0) + 1}"


def credential_of_cn(common_name: str) -> str:
    """The credential name a worker certificate's common name stands for in the run's keys
    (protocol/keys.py): "shared" for site init's gaitopt-worker, "NAME.K" for
    gaitopt-worker-NAME.K. CredentialError for any other name."""
    if common_name == SHARED_CN:
        return SHARED
    rest = common_name[len(CN_PREFIX):] if common_name.startswith(CN_PREFIX) else ""
    name, dot, k = rest.rpartition(".")
    if not (dot and NAME_RE.fullmatch(name) and k.isdigit()):
        raise CredentialError(f"{common_name!r} is not a worker certificate's common name "
                              f"({SHARED_CN} or {CN_PREFIX}NAME.K)")
    return rest


def default_registry() -> WorkerRegistry:
    """A site without workers.toml: the shared worker certificate, admitted."""
    return WorkerRegistry(credentials=(WorkerCredential(name=SHARED, common_name=SHARED_CN, issued=""),))


def check_name(name: str, where: str = "worker name") -> str:
    """``name`` if it is a usable worker name, else CredentialError saying the rule."""
    if not isinstance(name, str) or not NAME_RE.fullmatch(name):
        raise CredentialError(f"{where}: {name!r} is not a worker name (1-32 characters: lower-case "
                              f"letters, digits and '-', starting with a letter or digit)")
    return name


def _check_entry(e: Any, where: str) -> WorkerCredential:
    if not isinstance(e, dict):
        raise CredentialError(f"{where}: expected a table, got {e!r:.80}")
    names = [f.name for f in dataclasses.fields(WorkerCredential)]
    unknown = sorted(set(e) - set(names))
    if unknown:
        raise CredentialError(f"{where}: unknown key(s) {', '.join(unknown)}; known: {', '.join(names)}")
    for key in ("name", "common_name", "issued"):
        if key not in e:
            raise CredentialError(f"{where}: the key {key} is missing")
    for key, value in e.items():
        if not isinstance(value, str):
            raise CredentialError(f"{where}.{key}: expected a string, got {value!r:.80}")
    name = e["name"]
    if name != SHARED:
        check_name(name, f"{where}.name")
    cn = e["common_name"]
    if name == SHARED:
        if cn != SHARED_CN:
            raise CredentialError(f"{where}.common_name: the shared credential's common name is "
                                  f"{SHARED_CN!r}, got {cn!r:.80}")
    else:
        m = re.fullmatch(re.escape(CN_PREFIX + name) + r"\.([1-9][0-9]{0,5})", cn)
        if m is None:
            raise CredentialError(f"{where}.common_name: expected {CN_PREFIX}{name}.K (K = 1, 2, ...), "
                                  f"got {cn!r:.80}")
    for key in ("issued", "revoked"):
        v = e.get(key, "")
        if v and not TIME_RE.fullmatch(v):
            raise CredentialError(f"{where}.{key}: expected a UTC time like 2026-01-31T12:00:00Z, "
                                  f"got {v!r:.80}")
    if name != SHARED and not e["issued"]:
        raise CredentialError(f"{where}.issued: empty (every issued certificate has a time)")
    for key in ("serial", "sha256"):
        if not HEX_RE.fullmatch(e.get(key, "")):
            raise CredentialError(f"{where}.{key}: expected lower-case hex digits, got {e[key]!r:.80}")
    if len(e.get("reason", "")) > MAX_REASON or "\n" in e.get("reason", ""):
        raise CredentialError(f"{where}.reason: at most {MAX_REASON} characters on one line")
    return WorkerCredential(**e)


def parse_registry(text: str, path: Path) -> WorkerRegistry:
    """WorkerRegistry from the text of ``path``; CredentialError naming the entry and key."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise CredentialError(f"{path}: not readable TOML: {exc}") from None
    unknown = sorted(set(data) - {"format", "worker"})
    if unknown:
        raise CredentialError(f"{path}: unknown key(s) {', '.join(unknown)} (only format and [[worker]])")
    if data.get("format") != FORMAT:
        raise CredentialError(f"{path}: format must be {FORMAT}, got {data.get('format')!r:.40}")
    entries = data.get("worker", [])
    if not isinstance(entries, list):
        raise CredentialError(f"{path}: worker must be an array of tables ([[worker]])")
    creds = []
    seen_cn: dict[str, int] = {}
    active: dict[str, int] = {}
    for i, e in enumerate(entries):
        where = f"{path}: worker[{i}]"
        name = e.get("name") if isinstance(e, dict) else None
        if isinstance(name, str) and (name == SHARED or NAME_RE.fullmatch(name)):
            where += f" ({name})"  # only a valid name is echoed
        c = _check_entry(e, where)
        if c.common_name in seen_cn:
            raise CredentialError(f"{where}.common_name: {c.common_name} is also worker[{seen_cn[c.common_name]}]")
        seen_cn[c.common_name] = i
        if c.active:
            if c.name in active:
                raise CredentialError(f"{where}: {c.name} has two valid credentials "
                                      f"(worker[{active[c.name]}] too); revoke one")
            active[c.name] = i
        creds.append(c)
    return WorkerRegistry(credentials=tuple(creds), path=path)


def load_registry(site_dir: Path) -> WorkerRegistry:
    """DIR/workers.toml, or the default registry when there is none."""
    path = Path(site_dir) / REGISTRY_FILE
    if not path.exists():
        return default_registry()
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise CredentialError(f"{path}: cannot be read: {exc}") from None
    return parse_registry(text, path)


def registry_text(reg: WorkerRegistry) -> str:
    """workers.toml for ``reg`` (every value is validated ASCII, so JSON quoting is TOML)."""
    import json
    out = ["# gaitopt site: worker credentials (`gaitopt site add-worker|revoke`; README, site",
           "# administration). Copy it to the coordinator and router hosts after every change.",
           f"format = {FORMAT}", ""]
    for c in reg.credentials:
        out.append("[[worker]]")
        for f in dataclasses.fields(WorkerCredential):
            out.append(f"{f.name} = {json.dumps(getattr(c, f.name))}")
        out.append("")
    return "\n".join(out)


# ------------------------------------------------------------------------ private files
def write_private(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically, mode 600."""
    import os

    from .files import atomic_write
    old = os.umask(0o077)
    try:
        atomic_write(path, text.encode())
        os.chmod(path, 0o600)
    finally:
        os.umask(old)


def new_password_line(user: str) -> str:
    """"user:password" with a fresh random password (192 bits, hex)."""
    import secrets
    return f"{user}:{secrets.token_hex(24)}"


def read_dictionary(path: Path) -> list[str]:
    """The "user:password" lines of zenoh's usrpwd dictionary ``path`` (none if absent);
    CredentialError naming the line if one is not of that form."""
    if not Path(path).exists():
        return []
    lines = []
    for i, line in enumerate(Path(path).read_text().splitlines(), 1):
        if not line.strip():
            continue
        user, sep, pw = line.partition(":")
        if not sep or not user or not pw or any(c.isspace() for c in line):
            raise CredentialError(f"{path}:{i}: expected user:password (no spaces)")
        lines.append(line)
    return lines


def dictionary_set(path: Path, line: str) -> None:
    """Add (or replace) the user of ``line`` in the dictionary ``path``."""
    user = line.split(":", 1)[0]
    kept = [x for x in read_dictionary(path) if x.split(":", 1)[0] != user]
    write_private(path, "\n".join(kept + [line]) + "\n")


def dictionary_remove(path: Path, user: str) -> bool:
    """Remove ``user`` from the dictionary ``path``; whether it was there."""
    lines = read_dictionary(path)
    kept = [x for x in lines if x.split(":", 1)[0] != user]
    write_private(path, "\n".join(kept) + ("\n" if kept else ""))
    return len(kept) != len(lines)
