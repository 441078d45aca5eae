"""Helpers of the security and verification tests (tests/system/test_security.py,
test_verification.py): sessions of this test process with a site role's certificate, and
encoding as a hostile peer would."""
from __future__ import annotations

import json

from helpers_proc import free_port, init_site, wait_for, write_hs071_config
from protocol import codec, keys
from protocol import site as site_mod
from protocol.transport import open_session


def load_new_site(path) -> site_mod.Site:
    """`gaitopt site init PATH`, loaded."""
    return site_mod.load_site(init_site(path))


class Peer:
    """A session of this test process with ``role``'s certificate (None: a TLS client with
    the CA but no certificate of its own)."""

    def __init__(self, site: site_mod.Site, role: str | None, endpoint: str):
        if role is None:
            settings = {"transport/link/tls": {"root_ca_certificate": str(site.dir / "ca.pem")}}
        else:
            settings = site_mod.session_settings(site, role)
        self.session = open_session("client", connect=(endpoint,), settings=settings)

    def ask(self, key: str, msg, timeout: float = 5.0):
        """The decoded reply to ``msg`` on ``key``, or None when nothing answered."""
        rep = self.session.request(key, msg if isinstance(msg, bytes) else codec.encode(msg), timeout)
        return None if rep.data is None else codec.decode(rep.data)

    def status(self) -> dict | None:
        rep = self.session.request(keys.STATUS_ANY, b"", 3.0)
        return None if rep.data is None else json.loads(rep.data)

    def close(self) -> None:
        self.session.close()


def try_or_none(fn):
    try:
        return fn()
    except Exception:
        return None


def encode_unchecked(msg) -> bytes:
    """Encode ``msg`` as a hostile peer would: without this side's length limits (the string
    limits of codec's per-type encoding plans raised for the one call)."""
    saved = codec._ENCODE_PLAN
    codec._ENCODE_PLAN = {cls: tuple((f, put, where, 1 << 30) for f, put, where, _ in plan)
                          for cls, plan in saved.items()}
    try:
        return codec.encode(msg)
    finally:
        codec._ENCODE_PLAN = saved


def hs071_through_router(procs, tmp_path, site: site_mod.Site, zenohd: str | None = None):
    """`gaitopt router --site` (or, given its path, zenohd with the site's zenohd.json5) on
    TLS and an hs071 coordinator (batch size 1) connected to it, with an admin session that
    has seen the run waiting through the router.
    (router process, coordinator process, admin Peer, the router's endpoint)."""
    rport, cport = free_port(), free_port()
    rep = f"tls/127.0.0.1:{rport}"
    s = ["--site", str(site.dir)]
    if zenohd is None:
        router = procs.start("router", "router", "--listen", rep, *s)
    else:
        router = procs.start("zenohd", "-c", str(site.dir / "zenohd.json5"), "-l", rep, program=zenohd)
    cfg = write_hs071_config(tmp_path / "run.toml", batch_size=1)
    coord = procs.start("coord", "coordinator", "--config", str(cfg), "--run-dir", str(tmp_path / "run"),
                        "--listen", f"tls/127.0.0.1:{cport}", "--connect", rep, *s)
    admin = wait_for(lambda: try_or_none(lambda: Peer(site, "admin", rep)), "an admin session", procs=procs)
    try:
        wait_for(lambda: (d := admin.status()) and d["state"] == "waiting", "status through the router",
                 procs=procs)
    except BaseException:
        admin.close()
        raise
    return router, coord, admin, rep
