"""deploy/container/: no container engine runs on these machines, so the image is never built
here. What can be checked is checked: the Containerfile copies every package pyproject.toml
installs, and every command in compose.yaml is one `gaitopt` accepts (its own parser)."""
from __future__ import annotations

import json
import re
import tomllib

from helpers_proc import REPO

DIR = REPO / "deploy" / "container"


def test_containerfile_copies_every_package():
    text = (DIR / "Containerfile").read_text()
    packages = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"]
    copied = set(re.findall(r"^COPY (\S+) ", text, re.M))
    for top in {p.split(".")[0] for p in packages}:
        assert top in copied, f"Containerfile does not COPY {top}/ (pyproject installs it)"
    assert "pyproject.toml" in text and "README.md" in text  # pip install . needs both
    assert re.search(r'^ENTRYPOINT \["gaitopt"\]', text, re.M)


def test_compose_commands_parse():
    from deploy.cli import build_parser
    text = (DIR / "compose.yaml").read_text()
    services = text.split("\nservices:\n", 1)[1].split("\nvolumes:\n", 1)[0]
    commands = {}
    for block in re.split(r"^(?=  \w+:$)", services, flags=re.M):
        name = re.match(r"  (\w+):$", block, re.M)
        cmd = re.search(r"^    command: (\[.*?\])", block, re.M | re.S)
        if name and cmd:
            commands[name.group(1)] = json.loads(cmd.group(1))
    assert set(commands) == {"router", "coordinator", "worker"}, commands
    parser = build_parser()
    for service, argv in commands.items():
        args = parser.parse_args(argv)  # SystemExit (a failure) on an unknown option
        assert args.command == service, (service, argv)
        # the secure default: the site, TLS endpoints, never --insecure
        assert args.site is not None and "--insecure" not in argv, (service, argv)
        eps = (getattr(args, "listen", None) or []) + ([args.connect] if isinstance(args.connect, str) else (args.connect or []))
        assert eps and all(e.startswith("tls/") for e in eps), (service, argv)
    cfg = re.search(r'"\.\./zenohd/zenohd\.json5:/etc/zenohd/zenohd\.json5:ro"', text)
    assert cfg and "/etc/zenohd/zenohd.json5" in commands["router"]
    assert (DIR / ".." / "quick.toml").exists() and (DIR / ".." / "zenohd" / "zenohd.json5").exists()
