"""coordinator/accesswatch.py: when the coordinator reopens its session for a new access
control. A site directory with placeholder certificate files (AccessWatch only loads and
checks the site; the TLS side is tests/system/test_security_revocation.py)."""
from __future__ import annotations

import os

import pytest

from coordinator.accesswatch import AccessWatch, access_digest
from protocol import credentials as cr
from protocol import site as site_mod


def _cred(name: str, k: int = 1, revoked: str = "") -> cr.WorkerCredential:
    cn = cr.SHARED_CN if name == cr.SHARED else f"{cr.CN_PREFIX}{name}.{k}"
    return cr.WorkerCredential(name=name, common_name=cn, issued="2026-01-01T00:00:00Z", revoked=revoked)


def _write_registry(d, *creds: cr.WorkerCredential) -> None:
    cr.write_private(d / cr.REGISTRY_FILE, cr.registry_text(cr.WorkerRegistry(tuple(creds))))
    st = os.stat(d / cr.REGISTRY_FILE)  # a new mtime even within the file system's clock tick
    os.utime(d / cr.REGISTRY_FILE, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))


@pytest.fixture
def site(tmp_path) -> site_mod.Site:
    d = tmp_path / "site"
    d.mkdir()
    site_mod.write_site_file(d, "test")
    for f in ("ca.pem", "coordinator.pem", "coordinator.key"):
        (d / f).write_text("placeholder\n")
    os.chmod(d / "coordinator.key", 0o600)
    _write_registry(d, _cred(cr.SHARED), _cred("good"), _cred("bad"))
    return site_mod.load_site(d)


def test_a_revocation_is_seen_once_and_an_unchanged_file_is_not(site):
    lines: list[str] = []
    w = AccessWatch(site, lines.append, every_s=1.0)
    assert w.poll(0.0) is None  # nothing changed
    _write_registry(site.dir, _cred(cr.SHARED), _cred("good"), _cred("bad", revoked="2026-01-02T00:00:00Z"))
    assert w.poll(0.5) is None  # not due yet: the files are stat-ed once a second
    new = w.poll(1.0)
    assert new is not None and new.admitted_workers() == (cr.SHARED_CN, "gaitopt-worker-good.1")
    assert w.poll(2.0) is None  # reported once
    assert lines == []


def test_a_rewrite_that_admits_the_same_names_reopens_nothing(site):
    w = AccessWatch(site, print)
    before = access_digest(site)
    # the same admitted set, written again (e.g. a revoked entry's reason edited): no reopen
    _write_registry(site.dir, _cred(cr.SHARED), _cred("good"), _cred("bad"))
    assert w.poll(10.0) is None
    assert access_digest(site_mod.load_site(site.dir)) == before
    _write_registry(site.dir, _cred(cr.SHARED), _cred("good"), _cred("bad"), _cred("new"))
    assert "gaitopt-worker-new.1" in w.poll(20.0).admitted_workers()  # a new worker: admitted live


def test_a_file_that_does_not_load_keeps_the_access_control_and_says_so_once(site):
    lines: list[str] = []
    w = AccessWatch(site, lines.append)
    (site.dir / cr.REGISTRY_FILE).write_text("format = 1\n[[worker]]\nname = 3\n")
    assert w.poll(10.0) is None
    assert len(lines) == 1 and "do not load" in lines[0] and cr.REGISTRY_FILE in lines[0]
    os.utime(site.dir / cr.REGISTRY_FILE, ns=(0, 123_000_000_000))  # touched, still broken
    assert w.poll(20.0) is None and len(lines) == 1  # not repeated
    _write_registry(site.dir, _cred(cr.SHARED), _cred("good"))
    new = w.poll(30.0)
    assert new is not None and new.admitted_workers() == (cr.SHARED_CN, "gaitopt-worker-good.1")


def test_a_key_made_readable_by_others_is_refused_not_loaded(site):
    lines: list[str] = []
    w = AccessWatch(site, lines.append)
    os.chmod(site.dir / "coordinator.key", 0o644)
    _write_registry(site.dir, _cred(cr.SHARED))
    assert w.poll(10.0) is None
    assert "readable by group/others" in lines[0]


def test_status_counts_the_reloads_and_the_table_shows_them():
    from coordinator.status import Status, format_table
    st = Status(run_id="r", problem="hs071")
    assert st.document()["access_reloads"] == 0
    assert "access control reloaded" not in format_table(st.document())
    st.access_reloads = 2
    assert "access control reloaded 2x" in format_table(st.document())
