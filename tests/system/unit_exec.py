"""Run a unit's ExecStart the way systemd expands it (for machines where systemd is not PID 1):
the [Service] keys, Environment= and EnvironmentFile= (optional with "-"), the specifiers
%i %l %%, "$VAR" split into words and "${VAR}" as one word (also inside a word)."""
from __future__ import annotations

import re
import shlex
import socket
from pathlib import Path


def unit_service(path: Path) -> dict[str, list[str]]:
    """[Service] key -> values (in order) of a unit file."""
    out: dict[str, list[str]] = {}
    section = None
    for line in path.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("["):
            section = line
            continue
        if section == "[Service]":
            k, _, v = line.partition("=")
            out.setdefault(k, []).append(v)
    return out


def environment(svc: dict[str, list[str]]) -> dict[str, str]:
    env: dict[str, str] = {}
    for v in svc.get("Environment", []):
        for assign in shlex.split(v):  # Environment="A=b c" D=e
            k, _, val = assign.partition("=")
            env[k] = val
    for v in svc.get("EnvironmentFile", []):
        p = Path(v.lstrip("-"))
        if not p.exists():
            assert v.startswith("-"), f"EnvironmentFile {p} missing and not optional"
            continue
        for line in p.read_text().splitlines():
            if line.strip() and not line.lstrip().startswith("#"):
                k, _, val = line.partition("=")
                env[k.strip()] = val.strip().strip('"')
    return env


def exec_start(svc: dict[str, list[str]], instance: str = "") -> tuple[list[str], dict[str, str]]:
    """ExecStart as argv, with systemd's specifiers (%i %l %%) and variables ($X: split into
    words; ${X}: one word, also inside a word) expanded."""
    env = environment(svc)
    (line,) = svc["ExecStart"]
    line = line.replace("%i", instance).replace("%l", socket.gethostname().split(".")[0]).replace("%%", "%")
    argv: list[str] = []
    for word in line.split():
        m = re.fullmatch(r"\$([A-Za-z_][A-Za-z0-9_]*)", word)
        if m:
            argv += env.get(m.group(1), "").split()
            continue
        argv.append(re.sub(r"\$\{([A-Za-z_][A-Za-z0-9_]*)\}", lambda mm: env.get(mm.group(1), ""), word))
    return argv, env
