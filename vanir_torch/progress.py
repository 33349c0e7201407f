"""A small terminal progress bar (no dependency): `for step in progress(range(n), "explore"): ...`."""

from __future__ import annotations

import sys
import time
from typing import Iterable, Iterator, TypeVar

T = TypeVar("T")


def progress(items: Iterable[T], label: str, total: int | None = None, enabled: bool = True) -> Iterator[T]:
    """Yield items while drawing `label [####....] done/total rate ETA` on stderr (a TTY or not)."""
    total = total if total is not None else len(items)  # type: ignore[arg-type]
    if not enabled:
        yield from items
        return
    start = last_draw = time.perf_counter()
    interactive = sys.stderr.isatty()
    for done, item in enumerate(items):
        yield item
        now = time.perf_counter()
        finished = done + 1 == total
        # Redraw at most 10 times a second on a terminal; every 10% in a log file.
        due = (now - last_draw > 0.1) if interactive else (total >= 10 and (done + 1) % max(total // 10, 1) == 0)
        if due or finished:
            last_draw = now
            rate = (done + 1) / max(now - start, 1e-9)
            remaining = (total - done - 1) / rate
            filled = int(30 * (done + 1) / max(total, 1))
            line = f"{label} [{'#' * filled}{'.' * (30 - filled)}] {done + 1}/{total} {rate:.1f}/s ETA {remaining:.0f}s"
            # "\x1b[K" clears the rest of a longer line drawn before ("ETA 10s" -> "ETA 9s", not "9ss").
            sys.stderr.write(("\r" + line + "\x1b[K") if interactive else (line + "\n"))
            if finished and interactive:
                sys.stderr.write("\n")
            sys.stderr.flush()
