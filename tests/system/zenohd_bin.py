"""Where the tests find zenohd: $GAITOPT_ZENOHD, then PATH, then the cache that
deploy/zenohd/build.sh fills. A found binary must report the version build.sh builds."""
from __future__ import annotations

import os
import re
import shutil
import subprocess
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]
ZENOHD_CONFIG = REPO / "deploy" / "zenohd" / "zenohd.json5"


def wanted_version() -> str:
    text = (REPO / "deploy" / "zenohd" / "build.sh").read_text()
    return re.search(r"^VERSION=(\S+)", text, re.M).group(1)


def find_zenohd() -> tuple[str | None, str]:
    """(path, "") of a usable zenohd, or (None, why not) in words for a skip message."""
    version = wanted_version()
    cache = Path(os.environ.get("GAITOPT_ZENOHD_CACHE")
                 or Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "gaitopt" / "zenohd")
    candidates = [os.environ.get("GAITOPT_ZENOHD"), shutil.which("zenohd"),
                  str(cache / version / "bin" / "zenohd")]
    seen = []
    for c in candidates:
        if not c or not os.access(c, os.X_OK):
            continue
        out = subprocess.run([c, "--version"], capture_output=True, text=True, timeout=30)
        if version in out.stdout + out.stderr:
            return c, ""
        seen.append(f"{c} ({(out.stdout + out.stderr).strip()[:60]!r})")
    why = f"zenohd {version} is not installed (looked at $GAITOPT_ZENOHD, PATH, {cache / version / 'bin'})"
    if seen:
        why += f"; other versions found: {', '.join(seen)}"
    return None, why + "; build it with deploy/zenohd/build.sh (once; 14 min measured on a busy 2-core machine)"
