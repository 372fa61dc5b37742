"""Progress on standard error for the commands that run for more than a few seconds.

One place decides whether a bar is shown: only when standard error is a terminal and the command
was not asked for machine output (``--json``) or quiet. The bar is tqdm's (rate and time left);
where tqdm is not installed (the firmware-only install never runs these commands, but a user may
run ``twip`` from it) the work goes on without a bar.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable, Iterator
from typing import Any, TypeVar

T = TypeVar("T")


def wanted(quiet: bool = False, stream: Any = None) -> bool:
    """True when a progress bar should be drawn: not quiet and the stream (stderr) is a terminal."""
    stream = sys.stderr if stream is None else stream
    if quiet:
        return False
    isatty = getattr(stream, "isatty", None)
    return bool(isatty and isatty())


class Progress:
    """A bar over ``total`` steps of ``unit``; ``update(n)`` advances, ``note(text)`` names the step.

    Use as a context manager. When not ``wanted`` (or tqdm is missing) every method is a no-op.
    """

    def __init__(self, total: float | None, desc: str = "", unit: str = "it", quiet: bool = False, stream: Any = None):
        self._bar = None
        stream = sys.stderr if stream is None else stream
        if not wanted(quiet, stream):
            return
        try:
            from tqdm import tqdm
        except ImportError:  # the plain install: no bar, the work is the same
            return
        self._bar = tqdm(total=total, desc=desc, unit=unit, file=stream, dynamic_ncols=True, leave=True)

    @property
    def shown(self) -> bool:
        return self._bar is not None

    def update(self, n: float = 1) -> None:
        if self._bar is not None:
            self._bar.update(n)

    def note(self, text: str) -> None:
        if self._bar is not None:
            self._bar.set_postfix_str(text, refresh=True)

    def write(self, text: str) -> None:
        """A line above the bar (or plainly to the stream when there is no bar)."""
        if self._bar is not None:
            self._bar.write(text, file=sys.stderr)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def track(
    items: Iterable[T], total: int | None = None, desc: str = "", unit: str = "it", quiet: bool = False
) -> Iterator[T]:
    """Iterate ``items`` with a bar (see ``Progress``)."""
    if total is None and hasattr(items, "__len__"):
        total = len(items)  # type: ignore[arg-type]
    with Progress(total, desc=desc, unit=unit, quiet=quiet) as bar:
        for item in items:
            yield item
            bar.update(1)


def say(bar, text: str) -> None:
    """Print ``text`` on stdout, above the progress bar when one is drawn (tools/progress.py)."""
    if bar.shown:
        from tqdm import tqdm

        tqdm.write(text, file=sys.stdout)
        sys.stdout.flush()
    else:
        print(text, flush=True)
