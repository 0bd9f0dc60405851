"""Where a run or a result came from: code version, command line, library versions, machine.

Written into ``config.json`` of a training run and into every ``result.json``, so a number
in a table can be traced to the code and the command that made it.
"""

from __future__ import annotations

import datetime as _dt
import functools
import os
import platform
import subprocess
import sys
from importlib import metadata
from pathlib import Path
from typing import Any

from vlmagent import __version__

LIBRARIES = ("torch", "transformers", "peft", "accelerate", "bitsandbytes", "gymnasium",
             "minigrid")


@functools.cache
def git_commit() -> str | None:
    """The commit of the vlmagent checkout this package runs from (``+dirty`` when it has
    uncommitted changes), or None for an installed wheel or without git."""
    root = Path(__file__).resolve().parent.parent
    if not (root / ".git").exists():
        return None
    try:
        run = functools.partial(subprocess.run, cwd=root, capture_output=True, text=True,
                                timeout=5, check=True)
        commit = run(["git", "rev-parse", "HEAD"]).stdout.strip()
        dirty = run(["git", "status", "--porcelain", "--untracked-files=no"]).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return commit + ("+dirty" if dirty else "")


@functools.cache
def library_versions() -> dict[str, str | None]:
    out: dict[str, str | None] = {}
    for name in LIBRARIES:
        try:
            out[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            out[name] = None
    return out


def provenance() -> dict[str, Any]:
    """This process's provenance record (JSON-ready)."""
    return {
        "vlmagent": __version__,
        "git_commit": git_commit(),
        "command": [Path(sys.argv[0]).name, *sys.argv[1:]] if sys.argv else [],
        "time": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "python": platform.python_version(),
        "libraries": library_versions(),
        "machine": f"{platform.machine()} {os.cpu_count()} cores",
        "torch_threads": _torch_threads(),
    }


def _torch_threads() -> int | None:
    torch = sys.modules.get("torch")
    return int(torch.get_num_threads()) if torch is not None else None
