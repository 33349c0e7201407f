"""Writing a file whole or not at all (every file of a results folder and every checkpoint), and
the checksums that let a folder's files be checked when they are read back."""

from __future__ import annotations

import errno
import hashlib
import json
import os
import shutil
from contextlib import contextmanager
from pathlib import Path
from typing import Callable

LOW_SPACE = 1 << 20  # bytes: below this, a failed write is taken for a full disk


class DiskFullError(OSError):
    """A file could not be written because its disk is full (the message names the file)."""


@contextmanager
def reporting_full_disk(path: Path):
    """Turn a write of `path` that failed for a full disk (ENOSPC, or torch's zip writer's opaque
    "unexpected pos", which it raises instead) into a DiskFullError naming the file."""
    try:
        yield
    except (OSError, RuntimeError) as error:
        full = getattr(error, "errno", None) == errno.ENOSPC
        if not full and isinstance(error, RuntimeError) and "unexpected pos" in str(error):
            full = shutil.disk_usage(Path(path).parent).free < LOW_SPACE
        if full:
            raise DiskFullError(errno.ENOSPC, f"the disk is full: {path} could not be written; free some space and "
                                "rerun the same command (what finished is kept)") from None
        raise


def write_atomically(path: str | Path, write: Callable[[Path], None]) -> Path:
    """Write `path` through write(partial), a temporary file beside it, flush that to disk and
    rename it over `path`: whoever reads it, or resumes after a kill, finds the old file or the new
    one, never a part. A full disk is a DiskFullError naming `path`, and the part is removed."""
    path = Path(path)
    partial = path.with_name(path.name + ".partial")
    try:
        with reporting_full_disk(path):
            write(partial)
            with open(partial, "rb+") as file:
                os.fsync(file.fileno())
    except BaseException:
        partial.unlink(missing_ok=True)
        raise
    os.replace(partial, path)
    return path


def write_text_atomically(path: str | Path, text: str) -> Path:
    """`write_atomically` of a text (UTF-8)."""
    return write_atomically(path, lambda partial: partial.write_text(text, encoding="utf-8"))


CHECKSUMS = "checksums.json"
"""The file of a folder of saved results that records the SHA-256 of each of its other files."""


def sha256(path: Path) -> str:
    digest = hashlib.sha256()
    with open(path, "rb") as file:
        for block in iter(lambda: file.read(1 << 20), b""):
            digest.update(block)
    return digest.hexdigest()


def write_checksums(folder: Path) -> None:
    """Record the SHA-256 of every file in `folder` in its checksums.json (written last)."""
    sums = {path.name: sha256(path) for path in sorted(folder.iterdir()) if path.is_file() and path.name != CHECKSUMS}
    write_text_atomically(folder / CHECKSUMS, json.dumps(sums, indent=2, sort_keys=True) + "\n")


def checksum_problem(path: Path, required: bool = True) -> str | None:
    """Why the file `path` does not match the checksums.json of its folder (None if it does): a
    file damaged on disk or replaced after it was written. A file the record does not list is a
    problem, and so is a folder without the record where it is `required` (a results folder: its
    agent folders always have one; a checkpoint saved by hand has none)."""
    record = Path(path).parent / CHECKSUMS
    try:
        sums = json.loads(record.read_text())
    except FileNotFoundError:
        return f"{record} is missing, so {Path(path).name} cannot be checked" if required else None
    except (OSError, ValueError):
        return f"{record} cannot be read"
    expected = sums.get(Path(path).name) if isinstance(sums, dict) else None
    if expected is None:
        return f"{record} does not list {Path(path).name}"
    if sha256(path) != expected:
        return f"{path} does not match the SHA-256 recorded when it was saved (damaged or replaced)"
    return None
