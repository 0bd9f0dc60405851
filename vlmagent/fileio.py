"""Atomic file writes: a crash (or a reader in another process) never sees half a file."""

from __future__ import annotations

import errno
import json
import math
import os
import tempfile
from pathlib import Path
from typing import Any

from vlmagent.errors import VlmAgentError


def write_text_atomic(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` via a temp file in the same folder, fsync, then rename."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", dir=path.parent)
    except OSError as exc:
        raise write_error(exc, path) from None
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException as exc:
        Path(tmp).unlink(missing_ok=True)
        if isinstance(exc, OSError):
            raise write_error(exc, path) from None
        raise


def write_error(exc: OSError, path: Path) -> VlmAgentError:
    """The one-line error for a failed write of ``path`` (nothing half-written is left)."""
    if exc.errno in (errno.ENOSPC, errno.EFBIG):
        return VlmAgentError(f"no space left on device while writing {path}")
    if isinstance(exc, (NotADirectoryError, FileExistsError)):
        return VlmAgentError(f"cannot write {path}: a file is in the way of its folder")
    return VlmAgentError(f"cannot write {path}: {exc.strerror or exc}")


def write_json_atomic(path: Path, data: Any) -> None:
    """``data`` as indented JSON, atomically (see :func:`write_text_atomic`)."""
    write_text_atomic(path, json.dumps(data, indent=2) + "\n")


def json_safe(value: Any) -> Any:
    """A copy that ``json.dumps(..., allow_nan=False)`` accepts: NaN/inf become null, numpy
    and 0-dim torch scalars become Python numbers, tuples become lists."""
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_safe(v) for v in value]
    if getattr(value, "shape", None) == () and callable(getattr(value, "item", None)):
        value = value.item()  # numpy scalar or 0-dim tensor
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
