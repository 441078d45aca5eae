"""Test "hosts" on one machine: Linux network namespaces joined by veth pairs (iproute2).

    hub (router + coordinator)  --veth--  host a (workers)
                                --veth--  host b (workers)

Every address lives only inside namespaces made here (10.213.N.1 on the hub's end of link N,
10.213.N.2 on the host's end); no interface of the machine's own namespace is touched or
given an address, and the namespaces have no route out, so their traffic cannot leave them.
Names carry the test process's pid, so concurrent runs on one machine do not collide.

``Hosts.create()`` raises ``NetnsUnavailable`` (with the kernel's or iproute2's own words)
where namespaces cannot be made: not root, no ``ip``, a kernel or sandbox that refuses them.
"""
from __future__ import annotations

import os
import shutil
import subprocess

SUBNET = "10.213"  # 10.213.<link>.1 hub side, 10.213.<link>.2 host side (inside netns only)


class NetnsUnavailable(RuntimeError):
    """Network namespaces cannot be made here (the message says why)."""


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    out = subprocess.run(["ip", *args], capture_output=True, text=True, timeout=30)
    if check and out.returncode != 0:
        raise RuntimeError(f"ip {' '.join(args)}: {out.stderr.strip() or out.stdout.strip()}")
    return out


class Hosts:
    """A hub namespace and worker-host namespaces, each worker host on its own veth link."""

    def __init__(self, workers: tuple[str, ...] = ("a", "b")):
        tag = f"gto{os.getpid() % 100000}"
        self.hub = f"{tag}hub"
        self.hosts = {w: f"{tag}{w}" for w in workers}
        # veth names (<= 15 chars): <tag>h<w> in the hub, <tag>w<w> in host w
        self.hub_if = {w: f"{tag}h{w}" for w in workers}
        self.host_if = {w: f"{tag}w{w}" for w in workers}
        self.link_no = {w: i + 1 for i, w in enumerate(workers)}
        self.made: list[str] = []

    def hub_addr(self, w: str) -> str:
        """The hub's address as seen from worker host ``w``."""
        return f"{SUBNET}.{self.link_no[w]}.1"

    def host_addr(self, w: str) -> str:
        return f"{SUBNET}.{self.link_no[w]}.2"

    def create(self) -> "Hosts":
        if shutil.which("ip") is None:
            raise NetnsUnavailable("no `ip` command (Debian package iproute2)")
        if os.geteuid() != 0:
            raise NetnsUnavailable(f"`ip netns add` needs root (running as uid {os.geteuid()})")
        probe = _ip("netns", "add", self.hub, check=False)
        if probe.returncode != 0:
            raise NetnsUnavailable(f"the kernel refused a network namespace: `ip netns add` said "
                                   f"{probe.stderr.strip()!r}")
        self.made.append(self.hub)
        try:
            _ip("-n", self.hub, "link", "set", "lo", "up")
            for w, ns in self.hosts.items():
                _ip("netns", "add", ns)
                self.made.append(ns)
                _ip("-n", ns, "link", "set", "lo", "up")
                # made in the hub namespace directly, the peer end straight into host w
                _ip("-n", self.hub, "link", "add", self.hub_if[w], "type", "veth",
                    "peer", "name", self.host_if[w], "netns", ns)
                _ip("-n", self.hub, "addr", "add", f"{self.hub_addr(w)}/24", "dev", self.hub_if[w])
                _ip("-n", ns, "addr", "add", f"{self.host_addr(w)}/24", "dev", self.host_if[w])
                _ip("-n", self.hub, "link", "set", self.hub_if[w], "up")
                _ip("-n", ns, "link", "set", self.host_if[w], "up")
        except Exception:
            self.destroy()
            raise
        return self

    def exec_prefix(self, ns: str) -> list[str]:
        """Argv prefix that runs a command inside namespace ``ns`` (ip netns exec execs it:
        the started process is the command itself, so signals reach it)."""
        return ["ip", "netns", "exec", ns]

    def link(self, w: str, up: bool) -> None:
        """Cut (down) or restore (up) worker host ``w``'s only link, at the hub's end."""
        _ip("-n", self.hub, "link", "set", self.hub_if[w], "up" if up else "down")

    def destroy(self) -> None:
        """Delete the namespaces made (their veths go with them). Idempotent."""
        for ns in reversed(self.made):
            _ip("netns", "del", ns, check=False)
        self.made.clear()
