"""Live revocation: the coordinator's access control follows the site's worker credentials.

zenoh 1.x reads ``access_control`` (and the user-password dictionary) once, when a session
opens; nothing in zenoh-python changes them on an open session. So when `gaitopt site revoke`
(or `add-worker`, `rotate`) rewrites DIR/workers.toml or DIR/passwords.txt, the coordinator
closes its session and opens a new one with the access control of the new files: the restart
with --resume, done in-process, without losing the optimizer's state, the batch in progress or
a single accepted result (coordinator/jobserver.py ``swap_session``: workers that do not come
back on the new session within ``REJOIN_S`` lose their leases, which go back to the queue).

Polled from the job server's loop (``poll``); the files are stat-ed at most every
``CHECK_EVERY_S`` and read only when their size or mtime changed. A site directory that no
longer loads (a half-edited workers.toml) is reported once and the current access control is
kept until the files load again: a bad edit never opens the run to anyone.
"""
from __future__ import annotations

import hashlib
import os
from pathlib import Path
from typing import Callable

from protocol import credentials as creds_mod
from protocol import site as site_mod

#: s between stat() calls of the watched files (the delay of a revocation taking effect)
CHECK_EVERY_S = 1.0


def watched_files(site: site_mod.Site) -> tuple[Path, ...]:
    """The files whose change changes a coordinator's access control: workers.toml (admitted
    common names), and with password_auth the zenoh dictionary (who may open links)."""
    files = [site.dir / creds_mod.REGISTRY_FILE]
    if site.config.password_auth:
        files.append(site.dictionary)
    return tuple(files)


def _stat_key(files: tuple[Path, ...]) -> tuple:
    out = []
    for p in files:
        try:
            s = os.stat(p)
            out.append((s.st_mtime_ns, s.st_size, s.st_ino))
        except OSError:
            out.append(None)
    return tuple(out)


def access_digest(site: site_mod.Site) -> str:
    """sha256 hex of what the coordinator's access control is made of: the admitted worker
    common names and, with password_auth, the dictionary's bytes."""
    h = hashlib.sha256("\n".join(site.admitted_workers()).encode())
    if site.config.password_auth:
        try:
            h.update(site.dictionary.read_bytes())
        except OSError as exc:
            raise site_mod.SiteError(f"site {site.dir}: {site.dictionary.name} cannot be read: {exc}") from None
    return h.hexdigest()


class AccessWatch:
    """Tells when the site's credentials changed in a way that changes the access control.

    ``poll(now)`` returns the reloaded Site when they did (once per change), else None;
    ``log`` gets one line per change seen, accepted or refused."""

    def __init__(self, site: site_mod.Site, log: Callable[[str], None], every_s: float = CHECK_EVERY_S):
        self.site = site
        self.log = log
        self.every_s = float(every_s)
        self.files = watched_files(site)
        self._stat = _stat_key(self.files)
        self._digest = access_digest(site)
        self._next = 0.0
        self._refused: str = ""  # the last refusal logged (not repeated while the files stay so)

    def poll(self, now: float) -> site_mod.Site | None:
        if now < self._next:
            return None
        self._next = now + self.every_s
        key = _stat_key(self.files)
        if key == self._stat:
            return None
        self._stat = key
        try:
            new = site_mod.load_site(self.site.dir)
            new.check("coordinator")
            digest = access_digest(new)
        except site_mod.SiteError as exc:
            text = str(exc)
            if text != self._refused:
                self._refused = text
                self.log(f"site credentials changed but do not load ({text}); keeping the current "
                         f"access control until they do")
            return None
        self._refused = ""
        if digest == self._digest:
            return None
        self._digest = digest
        self.site = new
        return new

