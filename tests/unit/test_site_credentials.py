"""A site's worker credentials (protocol/credentials.py) and the access control built from
them (protocol/site.py), without openssl or zenoh: workers.toml's validation (every error
names the file, the entry and the key), the common names of rotated credentials, the
admitted set, the usrpwd dictionary, and the ACL tables for per-worker subjects."""
from __future__ import annotations

from pathlib import Path

import pytest

from protocol import credentials as cr
from protocol import site as site_mod

P = Path("/site/workers.toml")
OK = """format = 1
[[worker]]
name = "shared"
common_name = "gaitopt-worker"
issued = "2026-01-01T00:00:00Z"
[[worker]]
name = "node1"
common_name = "gaitopt-worker-node1.1"
issued = "2026-01-01T00:00:00Z"
revoked = "2026-01-02T00:00:00Z"
reason = "rotated"
[[worker]]
name = "node1"
common_name = "gaitopt-worker-node1.2"
issued = "2026-01-02T00:00:00Z"
serial = "0a1b"
sha256 = "ff00"
"""


def test_registry_admits_what_is_not_revoked_and_rotation_gets_a_new_name():
    reg = cr.parse_registry(OK, P)
    assert reg.admitted() == ("gaitopt-worker", "gaitopt-worker-node1.2")
    assert reg.active("node1").common_name == "gaitopt-worker-node1.2"
    assert reg.next_common_name("node1") == "gaitopt-worker-node1.3"
    assert reg.next_common_name("node7") == "gaitopt-worker-node7.1"
    assert cr.parse_registry(cr.registry_text(reg), P).credentials == reg.credentials  # round trip
    assert cr.default_registry().admitted() == ("gaitopt-worker",)


@pytest.mark.parametrize("text, match", [
    ("format = 1\n[[worker]\n", r"/site/workers.toml: not readable TOML"),
    ("format = 2\n", r"format must be 1"),
    ("format = 1\nextra = 3\n", r"unknown key\(s\) extra"),
    ("format = 1\nworker = 3\n", r"array of tables"),
    (OK.replace('reason = "rotated"', "reason = 3"), r"worker\[1\] \(node1\)\.reason: expected a string"),
    (OK.replace('name = "node1"', 'name = "Node 1"', 1), r"worker\[1\]\.name: 'Node 1' is not a worker name"),
    (OK.replace("gaitopt-worker-node1.1", "gaitopt-worker-node2.1"), r"worker\[1\] \(node1\)\.common_name: "
                                                                      r"expected gaitopt-worker-node1\.K"),
    (OK.replace('common_name = "gaitopt-worker"', 'common_name = "gaitopt-admin"'), r"worker\[0\] \(shared\)"),
    (OK.replace('revoked = "2026-01-02T00:00:00Z"', 'revoked = "yesterday"'), r"worker\[1\] \(node1\)\.revoked"),
    (OK.replace('revoked = "2026-01-02T00:00:00Z"\n', ""), r"worker\[2\] \(node1\): node1 has two valid"),
    (OK.replace("gaitopt-worker-node1.2", "gaitopt-worker-node1.1"), r"worker\[2\].*also worker\[1\]"),
    (OK.replace('serial = "0a1b"', 'serial = "xyz"'), r"worker\[2\] \(node1\)\.serial"),
    (OK.replace('reason = "rotated"', 'color = "red"'), r"unknown key\(s\) color"),
    (OK.replace('issued = "2026-01-02T00:00:00Z"\nserial', 'serial'), r"worker\[2\] \(node1\): the key issued is missing"),
])
def test_a_corrupt_registry_is_refused_naming_the_entry(text, match):
    with pytest.raises(cr.CredentialError, match=match):
        cr.parse_registry(text, P)


def test_a_corrupt_registry_stops_the_site_from_loading(tmp_path):
    site_mod.write_site_file(tmp_path, "t")
    assert site_mod.load_site(tmp_path).admitted_workers() == ("gaitopt-worker",)  # no file: shared only
    (tmp_path / cr.REGISTRY_FILE).write_text("format = 1\n[[worker]]\nname = 7\n")
    with pytest.raises(site_mod.SiteError, match=r"workers.toml: worker\[0\]: the key common_name"):
        site_mod.load_site(tmp_path)


def test_credential_names_of_common_names():
    assert cr.credential_of_cn("gaitopt-worker") == "shared"
    assert cr.credential_of_cn("gaitopt-worker-node1.12") == "node1.12"
    for bad in ("gaitopt-admin", "gaitopt-worker-node1", "gaitopt-worker-Node.1", "gaitopt-worker-.1", ""):
        with pytest.raises(cr.CredentialError, match="common name"):
            cr.credential_of_cn(bad)


def test_worker_names():
    for ok in ("a", "node-1", "x" * 32):
        assert cr.check_name(ok) == ok
    for bad in ("", "-a", "A", "a.b", "a b", "x" * 33, "a/b", 7):
        with pytest.raises(cr.CredentialError, match="not a worker name"):
            cr.check_name(bad)


def test_dictionary_edits(tmp_path):
    d = tmp_path / "passwords.txt"
    cr.dictionary_set(d, "a:" + "1" * 16)
    cr.dictionary_set(d, "b:" + "2" * 16)
    cr.dictionary_set(d, "a:" + "3" * 16)  # replaced, not doubled
    assert cr.read_dictionary(d) == ["b:" + "2" * 16, "a:" + "3" * 16]
    assert cr.dictionary_remove(d, "b") and not cr.dictionary_remove(d, "b")
    assert d.stat().st_mode & 0o777 == 0o600
    d.write_text("nocolon\n")
    with pytest.raises(cr.CredentialError, match=r"passwords.txt:1: expected user:password"):
        cr.read_dictionary(d)


def _subjects(acl: dict) -> dict:
    return {s["id"]: s for s in acl["subjects"]}


def test_acl_admits_exactly_the_given_workers():
    acl = site_mod.access_control("coordinator", ["gaitopt-worker-a.1", "gaitopt-worker-b.2"])
    subj = _subjects(acl)
    assert subj["worker-0"]["cert_common_names"] == ["gaitopt-worker-a.1"]
    assert subj["worker-1"]["cert_common_names"] == ["gaitopt-worker-b.2"]
    # each certificate may send only on the keys of its own credential name (protocol/keys.py)
    rules = {r["id"]: r for r in acl["rules"]}
    assert rules["worker-0-queries-in"]["key_exprs"] == [
        "gaitopt/run", "gaitopt/*/lease/a.1", "gaitopt/*/result/a.1", "gaitopt/*/batch/*"]
    assert rules["worker-1-tokens-in"]["key_exprs"] == ["gaitopt/*/workers/b.2/*"]
    assert rules["router-queries-in"]["key_exprs"] == [
        "gaitopt/run", "gaitopt/*/lease/*", "gaitopt/*/result/*", "gaitopt/*/batch/*"]
    pol = {p["id"]: p for p in acl["policies"]}
    assert pol["worker-0-policy"]["subjects"] == ["worker-0"]
    assert set(pol["worker-0-policy"]["rules"]) == {"worker-0-queries-in", "worker-0-replies-out",
                                                    "worker-0-tokens-in"}
    router = {r["id"]: r for r in site_mod.access_control("router", ["gaitopt-worker"])["rules"]}
    assert router["worker-0-queries-in"]["key_exprs"][1:3] == ["gaitopt/*/lease/shared", "gaitopt/*/result/shared"]
    for role in ("coordinator", "router"):  # no admitted worker: no worker subject and no worker rule
        acl = site_mod.access_control(role, [])
        assert not any(s.startswith("worker") for s in _subjects(acl))
        assert not any(r["id"].startswith("worker-") for r in acl["rules"])
        assert all(s["cert_common_names"] for s in acl["subjects"])  # zenoh refuses empty lists
    # the worker's own table does not depend on the other workers
    assert site_mod.access_control("worker", []) == site_mod.access_control("worker")


def test_acl_with_password_auth_binds_user_to_certificate():
    acl = site_mod.access_control("coordinator", ["gaitopt-worker", "gaitopt-worker-a.1"], usernames=True)
    subj = _subjects(acl)
    assert subj["worker-1"] == {"id": "worker-1", "cert_common_names": ["gaitopt-worker-a.1"],
                                "usernames": ["gaitopt-worker-a.1"]}
    assert subj["admin"]["usernames"] == ["gaitopt-admin"]
    assert "usernames" not in subj["router"]  # the coordinator opens links to routers: they show no user
    pol = {p["id"]: p for p in acl["policies"]}
    assert pol["worker-0-policy"]["subjects"] == ["worker-0"] and pol["worker-1-policy"]["subjects"] == ["worker-1"]
    router = _subjects(site_mod.access_control("router", ["gaitopt-worker"], usernames=True))
    assert router["coordinator"]["usernames"] == ["gaitopt-coordinator"]
