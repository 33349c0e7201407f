"""Writing a file whole or not at all: every file of a results folder and every checkpoint."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Callable


def write_atomically(path: str | Path, write: Callable[[Path], None]) -> Path:
    """Write `path` through write(partial), a temporary file beside it, flush that to disk and
    rename it over `path`: whoever reads it, or resumes after a kill, finds the old file or the new
    one, never a part."""
    path = Path(path)
    partial = path.with_name(path.name + ".partial")
    write(partial)
    with open(partial, "rb+") as file:
        os.fsync(file.fileno())
    os.replace(partial, path)
    return path


def write_text_atomically(path: str | Path, text: str) -> Path:
    """`write_atomically` of a text (UTF-8)."""
    return write_atomically(path, lambda partial: partial.write_text(text, encoding="utf-8"))
