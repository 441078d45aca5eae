"""A gaitopt site: the private CA, the certificates and the access control every party uses.

A site directory (made by `gaitopt site init DIR`, see protocol/pki.py) holds ``site.toml``
(SiteConfig below), ``ca.pem`` and a certificate + key per role: coordinator, router, worker,
admin. A process opens its zenoh session for one role (``session_settings``):

* transport: TLS with mutual certificates (``transport/link/tls/*`` in zenoh 1.x): every
  link is encrypted, and both ends must show a certificate signed by the site CA; a
  client checks that the listener's certificate names the host it dialled;
* access control (``access_control`` in zenoh 1.x, subjects matched by the certificate's
  common name), default deny. Workers are admitted by the common names of the site's
  worker credentials that are not revoked (``DIR/workers.toml``, protocol/credentials.py:
  one certificate per worker from `gaitopt site add-worker`, the shared one of `site init`). The coordinator accepts queries on the work keys only from
  workers (and routers), status queries only from admins, liveliness tokens only from
  workers; it answers nothing else and accepts no declarations of queryables from anyone.
  A worker sends its queries only to, and takes replies only from, a coordinator or router
  certificate (a stolen worker certificate cannot pose as the coordinator).
* optionally (``password_auth``) zenoh's user-password authentication as a second factor:
  every credential has ``ROLE.password`` ("user:password", the user being its certificate's
  common name); the listening roles check them against ``DIR/passwords.txt``, and the
  access control requires the user to match the certificate, so a certificate alone, or a
  password alone, gets nothing. A revoked worker's user is removed from the dictionary: its
  session does not open at all.

Plain TCP (``check_endpoints``): a ``tcp/`` endpoint is the explicit choice of an
unauthenticated, unencrypted link. It is allowed on a loopback address with a warning; on
any other address only with ``--insecure``; never mixed with a site (use ``tls/``).
"""
from __future__ import annotations

import dataclasses
import ipaddress
import json
import os
import stat
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping, Sequence

from . import credentials as creds_mod
from . import keys
from .pki import COMMON_NAMES, ROLES, SERVER_ROLES

SITE_FILE = "site.toml"
ENV_SITE = "GAITOPT_SITE"  # default for --site

# Key expressions of the run's protocol, by who asks (protocol/keys.py).
WORK_KEYS = (keys.RUN, f"{keys.ROOT}/*/lease/*", f"{keys.ROOT}/*/result/*", f"{keys.ROOT}/*/batch/*")
STATUS_KEYS = (keys.RUN, keys.STATUS_ANY, keys.STATUS_ALL_RUNS)
TOKEN_KEYS = (f"{keys.ROOT}/*/workers/*/*",)
ALL_KEYS = (f"{keys.ROOT}/**",)


def worker_keys(cred: str) -> tuple[str, ...]:
    """The work keys one worker credential may query (its own lease and result keys: how the
    coordinator knows which certificate sent a query, protocol/keys.py)."""
    return (keys.RUN, f"{keys.ROOT}/*/lease/{cred}", f"{keys.ROOT}/*/result/{cred}", f"{keys.ROOT}/*/batch/*")


def worker_token_keys(cred: str) -> tuple[str, ...]:
    """The liveliness token keys one worker credential may declare."""
    return (f"{keys.ROOT}/*/workers/{cred}/*",)


class SiteError(ValueError):
    """The site directory or an endpoint choice is unusable; the message says what to do.
    (The `gaitopt` front reports it like a config error: exit code 2.)"""


def doc(text: str) -> dict:
    """Field metadata holding the one-line doc (the convention of model.configtools)."""
    return {"doc": text}


@dataclass(frozen=True)
class SiteConfig:
    """The [site] table of DIR/site.toml."""

    name: str = field(default="gaitopt", metadata=doc(
        "a label for people (default \"gaitopt\")"))
    ca_certificate: str = field(default="ca.pem", metadata=doc(
        "the site CA certificate, relative to the site directory (default \"ca.pem\")"))
    access_control: bool = field(default=True, metadata=doc(
        "zenoh access control by certificate common name, default deny (default true)"))
    verify_names: bool = field(default=True, metadata=doc(
        "a client checks the listener's certificate names the host it dialled (default true)"))
    password_auth: bool = field(default=False, metadata=doc(
        "zenoh user-password authentication as a second factor: ROLE.password files and "
        "passwords.txt (default false; `site init --password-auth`)"))


@dataclass(frozen=True)
class Site:
    """A loaded site directory."""

    dir: Path
    config: SiteConfig
    registry: creds_mod.WorkerRegistry = field(default_factory=creds_mod.default_registry)

    def cert(self, role: str) -> tuple[Path, Path]:
        return self.dir / f"{role}.pem", self.dir / f"{role}.key"

    def password_file(self, role: str) -> Path:
        return self.dir / f"{role}.password"

    @property
    def dictionary(self) -> Path:
        return self.dir / creds_mod.DICTIONARY_FILE

    def worker_credential(self) -> str:
        """The credential name of this site's worker certificate (worker.pem's common name
        through creds.credential_of_cn: what the worker's keys carry); SiteError if the
        certificate cannot be read or is not a worker's."""
        from .pki import PKIError, certificate_facts
        try:
            cn = certificate_facts(self.cert("worker")[0])["subject_cn"]
            return creds_mod.credential_of_cn(cn)
        except (PKIError, creds_mod.CredentialError) as exc:
            raise SiteError(f"site {self.dir}: worker.pem: {exc}") from None

    def admitted_workers(self) -> tuple[str, ...]:
        """Common names of the worker credentials that are not revoked (workers.toml)."""
        return self.registry.admitted()

    def check(self, role: str) -> None:
        """SiteError unless the CA and the role's certificate and key are there, and the key
        is readable by its owner only."""
        if role not in ROLES:
            raise SiteError(f"unknown site role {role!r} (one of {', '.join(ROLES)})")
        ca = self.dir / self.config.ca_certificate
        pem, key = self.cert(role)
        for p in (ca, pem, key):
            if not p.is_file():
                raise SiteError(f"site {self.dir}: {p.name} is missing (the {role} needs "
                                f"{ca.name}, {pem.name} and {key.name}; see `gaitopt site init`)")
        secret = [key]
        if self.config.password_auth:
            secret.append(self.password_file(role))
            if role in SERVER_ROLES:
                secret.append(self.dictionary)
        for p in secret:
            if not p.is_file():
                raise SiteError(f"site {self.dir}: {p.name} is missing (password_auth is on: the "
                                f"{role} needs {', '.join(q.name for q in secret[1:])})")
            mode = stat.S_IMODE(os.stat(p).st_mode)
            if mode & 0o077:
                raise SiteError(f"site {self.dir}: {p.name} is readable by group/others "
                                f"(mode {mode:o}); run chmod 600 {p}")

    def credentials(self, role: str) -> tuple[str, str]:
        """(user, password) of ``role``'s ROLE.password; SiteError naming the file if bad."""
        p = self.password_file(role)
        try:
            text = p.read_text().strip()
        except (OSError, UnicodeDecodeError) as exc:
            raise SiteError(f"site {self.dir}: {p.name} cannot be read: {exc}") from None
        user, sep, password = text.partition(":")
        if not sep or not user or len(password) < 16 or any(c.isspace() for c in text):
            raise SiteError(f"site {self.dir}: {p.name} must hold one line user:password "
                            f"(a password of 16 or more characters, no spaces)")
        return user, password


def write_site_file(site_dir: Path, name: str, config: SiteConfig | None = None) -> Path:
    """DIR/site.toml with ``config`` (default: SiteConfig(name=name))."""
    c = config if config is not None else SiteConfig(name=name)
    c = dataclasses.replace(c, name=name)
    lines = ["# gaitopt site (made by `gaitopt site init`); see README, site administration", "[site]"]
    for f in dataclasses.fields(SiteConfig):
        v = getattr(c, f.name)
        lines.append(f"{f.name} = {('true' if v else 'false') if isinstance(v, bool) else json.dumps(v)}")
    p = Path(site_dir) / SITE_FILE
    p.write_text("\n".join(lines) + "\n")
    return p


def load_site(site_dir: str | Path) -> Site:
    """Read DIR/site.toml; SiteError if the directory is not a site."""
    d = Path(site_dir).expanduser()
    f = d / SITE_FILE
    if not f.is_file():
        raise SiteError(f"{d} is not a gaitopt site ({SITE_FILE} not found; make one with "
                        f"`gaitopt site init {d}`)")
    try:
        data = tomllib.loads(f.read_text())
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise SiteError(f"{f}: not readable TOML: {exc}") from None
    unknown = set(data) - {"site"}
    if unknown:
        raise SiteError(f"{f}: unknown table(s) {', '.join(sorted(unknown))} (only [site])")
    config = site_config(data.get("site", {}), f"{f} [site]")
    try:
        registry = creds_mod.load_registry(d)
    except creds_mod.CredentialError as exc:
        raise SiteError(str(exc)) from None
    return Site(dir=d.resolve(), config=config, registry=registry)


def site_config(table: Mapping[str, Any], where: str) -> SiteConfig:
    """SiteConfig from the [site] table; SiteError naming ``where`` and the key for an
    unknown key or a value of the wrong type (every field is a string or a boolean)."""
    if not isinstance(table, Mapping):
        raise SiteError(f"{where}: expected a table, got {table!r}")
    defaults = SiteConfig()
    names = [f.name for f in dataclasses.fields(SiteConfig)]
    unknown = sorted(set(table) - set(names))
    if unknown:
        raise SiteError(f"{where}: unknown key(s) {', '.join(unknown)}; known: {', '.join(names)}")
    for key, value in table.items():
        want = type(getattr(defaults, key))
        if type(value) is not want:
            raise SiteError(f"{where}.{key}: expected {'true or false' if want is bool else 'a string'}, "
                            f"got {value!r}")
    return SiteConfig(**table)


# ------------------------------------------------------------------------ endpoint policy
def _host_of(endpoint: str) -> str:
    addr = endpoint.split("/", 1)[1] if "/" in endpoint else endpoint
    addr = addr.split("#", 1)[0].split("?", 1)[0]
    if addr.startswith("["):
        return addr[1:addr.find("]")]
    return addr.rsplit(":", 1)[0]


def is_loopback(endpoint: str) -> bool:
    host = _host_of(endpoint)
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def check_endpoints(endpoints: Sequence[str], site: Site | None, insecure: bool) -> list[str]:
    """Warnings to print for ``endpoints``; SiteError for a choice that is refused (module doc)."""
    warnings = []
    for e in endpoints:
        proto = e.split("/", 1)[0] if "/" in e else ""
        if proto == "tls":
            if site is None:
                raise SiteError(f"endpoint {e}: tls needs a site (--site DIR or {ENV_SITE})")
            continue
        if site is not None and not insecure:
            raise SiteError(f"endpoint {e}: a site is configured, so links must be tls/ "
                            f"(e.g. tls/{e.split('/', 1)[-1]}); plain {proto or '?'} would bypass it")
        if is_loopback(e):
            warnings.append(f"WARNING: {e} is plain {proto}: no encryption, no authentication; "
                            f"anyone on this host can join the run (use a site and tls/ endpoints)")
        elif insecure:
            warnings.append(f"WARNING: --insecure: {e} is plain {proto} on a network address: "
                            f"anyone who reaches it can read and change the run")
        else:
            raise SiteError(f"endpoint {e}: plain {proto or '?'} on a non-loopback address is "
                            f"refused (anyone who reaches it could join, read and change the run); "
                            f"use a site with tls/ endpoints, or pass --insecure")
    return warnings


# ------------------------------------------------------------------------ zenoh settings
def _rule(rid: str, messages: Sequence[str], flow: str, key_exprs: Sequence[str]) -> dict:
    return {"id": rid, "messages": list(messages), "flows": [flow], "permission": "allow",
            "key_exprs": list(key_exprs)}


#: who connects to (opens links towards) a session of each role: only an opener shows a
#: zenoh user (user-password authentication is one way), so only these subjects require one
OPENERS = {"coordinator": ("worker", "admin"), "router": ("worker", "admin", "coordinator"),
           "worker": (), "admin": ()}


def access_control(role: str, workers: Sequence[str] = (COMMON_NAMES["worker"],),
                   usernames: bool = False) -> dict:
    """The zenoh 1.x ``access_control`` table for a session of ``role`` (default deny).
    ``workers``: the worker common names admitted (a site's ``admitted_workers()``; none:
    no worker subject and no worker rule at all, since zenoh refuses an empty list).
    ``usernames``: with password_auth, a subject that opens links to ``role`` must also
    show the zenoh user named like its certificate (one subject per worker)."""
    cn = COMMON_NAMES
    rules: list[dict] = []
    policies: list[tuple[str, list[str]]] = []  # (who, rule ids)
    need_user = usernames
    subjects_of: dict[str, list[dict]] = {}
    for who in ("coordinator", "router", "admin"):
        subj = {"id": who, "cert_common_names": [cn[who]]}
        if need_user and who in OPENERS[role]:
            subj["usernames"] = [cn[who]]
        subjects_of[who] = [subj]
    # one subject per worker certificate, each allowed only the keys with its own credential
    # name (keys.py): zenoh then tells the coordinator, by the key, which certificate asked
    workers = list(dict.fromkeys(workers))
    worker_whos: list[tuple[str, str]] = []  # (who, credential)
    for i, w in enumerate(workers):
        who = f"worker-{i}"
        subj = {"id": who, "cert_common_names": [w]}
        if need_user and "worker" in OPENERS[role]:
            subj["usernames"] = [w]
        subjects_of[who] = [subj]
        worker_whos.append((who, creds_mod.credential_of_cn(w)))

    def allow(who: str, rid: str, messages, flow, key_exprs) -> None:
        if not subjects_of[who]:
            return
        rules.append(_rule(rid, messages, flow, key_exprs))
        for s, ids in policies:
            if s == who:
                ids.append(rid)
                return
        policies.append((who, [rid]))

    def allow_worker_in(who: str, cred: str) -> None:  # what one worker may send a server
        allow(who, f"{who}-queries-in", ["query"], "ingress", worker_keys(cred))
        allow(who, f"{who}-replies-out", ["reply"], "egress", worker_keys(cred))
        allow(who, f"{who}-tokens-in", ["liveliness_token"], "ingress", worker_token_keys(cred))

    if role == "coordinator":
        for who, cred in worker_whos:
            allow_worker_in(who, cred)
        allow("router", "router-queries-in", ["query"], "ingress", WORK_KEYS)
        allow("router", "router-replies-out", ["reply"], "egress", WORK_KEYS)
        allow("router", "router-tokens-in", ["liveliness_token"], "ingress", TOKEN_KEYS)
        allow("admin", "admin-queries-in", ["query"], "ingress", STATUS_KEYS)
        allow("admin", "admin-replies-out", ["reply"], "egress", STATUS_KEYS)
        allow("router", "router-status-in", ["query"], "ingress", STATUS_KEYS)
        allow("router", "router-status-out", ["reply"], "egress", STATUS_KEYS)
        allow("router", "router-declare-out", ["declare_queryable", "declare_liveliness_subscriber",
                                               "liveliness_query"], "egress", ALL_KEYS)
    elif role == "worker":
        for who in ("coordinator", "router"):
            allow(who, f"{who}-queries-out", ["query"], "egress", WORK_KEYS)
            allow(who, f"{who}-replies-in", ["reply"], "ingress", WORK_KEYS)
            allow(who, f"{who}-tokens-out", ["liveliness_token"], "egress", TOKEN_KEYS)
    elif role == "admin":
        for who in ("coordinator", "router"):
            allow(who, f"{who}-queries-out", ["query"], "egress", STATUS_KEYS)
            allow(who, f"{who}-replies-in", ["reply"], "ingress", STATUS_KEYS)
    elif role == "router":
        for who, cred in worker_whos:
            allow_worker_in(who, cred)
            allow(who, f"{who}-declares-out", ["declare_queryable"], "egress", ALL_KEYS)
        allow("admin", "admin-queries-in", ["query"], "ingress", STATUS_KEYS)
        allow("admin", "admin-replies-out", ["reply"], "egress", STATUS_KEYS)
        allow("admin", "admin-declares-out", ["declare_queryable"], "egress", ALL_KEYS)
        allow("coordinator", "coord-queries-out", ["query"], "egress", ALL_KEYS)
        allow("coordinator", "coord-replies-in", ["reply"], "ingress", ALL_KEYS)
        allow("coordinator", "coord-tokens-out", ["liveliness_token"], "egress", TOKEN_KEYS)
        allow("coordinator", "coord-declares-in", ["declare_queryable", "declare_liveliness_subscriber",
                                                   "liveliness_query"], "ingress", ALL_KEYS)
        allow("router", "router-all", ["query", "reply", "liveliness_token", "declare_queryable",
                                       "declare_liveliness_subscriber", "liveliness_query"],
              "ingress", ALL_KEYS)
        allow("router", "router-all-out", ["query", "reply", "liveliness_token", "declare_queryable",
                                           "declare_liveliness_subscriber", "liveliness_query"],
              "egress", ALL_KEYS)
    else:
        raise SiteError(f"unknown site role {role!r}")
    return {
        "enabled": True,
        "default_permission": "deny",
        "rules": rules,
        "subjects": [subj for who in sorted(w for w, _ in policies) for subj in subjects_of[who]],
        "policies": [{"id": f"{who}-policy", "subjects": [x["id"] for x in subjects_of[who]], "rules": ids}
                     for who, ids in policies],
    }


def session_settings(site: Site, role: str) -> dict[str, Any]:
    """zenoh config key -> JSON value for a session of ``role`` (TLS and access control)."""
    site.check(role)
    pem, key = site.cert(role)
    out: dict[str, Any] = {"transport/link/tls": {
        "root_ca_certificate": str(site.dir / site.config.ca_certificate),
        "listen_certificate": str(pem), "listen_private_key": str(key),
        "connect_certificate": str(pem), "connect_private_key": str(key),
        "enable_mtls": True,
        "verify_name_on_connect": bool(site.config.verify_names),
    }}
    if site.config.access_control:
        out["access_control"] = access_control(role, site.admitted_workers(), site.config.password_auth)
    if site.config.password_auth:
        user, password = site.credentials(role)
        auth = {"user": user, "password": password}
        if role in SERVER_ROLES:
            auth["dictionary_file"] = str(site.dictionary)
        out["transport/auth/usrpwd"] = auth
    return out


def resolve(site_dir: str | Path | None) -> Site | None:
    """The site of --site DIR, else of $GAITOPT_SITE, else None."""
    d = site_dir if site_dir else os.environ.get(ENV_SITE, "")
    return load_site(d) if d else None


def open_role_session(role: str, mode: str, listen: Sequence[str] = (), connect: Sequence[str] = (),
                      site: Site | None = None, insecure: bool = False, warn=None):
    """Open the zenoh session of ``role`` (protocol.transport.open_session) after the
    endpoint policy: TLS + access control with a site, plain TCP only as check_endpoints
    allows (its warnings go to ``warn``). SiteError for a refused choice."""
    from .transport import open_session
    for text in check_endpoints(tuple(listen) + tuple(connect), site, insecure):
        if warn is not None:
            warn(text)
    settings = session_settings(site, role) if site is not None else None
    return open_session(mode, listen=listen, connect=connect, settings=settings)
