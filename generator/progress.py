"""``tqdm`` progress bars where tqdm is installed (the ``render`` and ``train`` extras), silent no-op bars where it
is not: the reader's commands (``verify``, ``migrate``, ``export-bop``) run on the core install (``pip install .``:
numpy, Pillow, OpenEXR).

One progress rule for every long command (issue 33): a bar on a terminal; otherwise (piped, a log file, a batch
job) one line on stderr every ``LINE_EVERY_S`` seconds (``desc: n/total unit, rate, elapsed``: ``_LineBar``);
nothing with ``--quiet`` (``disable=True``)."""

from __future__ import annotations

import sys
import time
from collections.abc import Iterable, Iterator
from typing import Any

__all__ = ["LINE_EVERY_S", "tqdm"]

#: Off a terminal: seconds between two progress lines.
LINE_EVERY_S = 30.0


class _NoBar:
    """What these commands use of a tqdm bar, doing nothing: iteration, ``update``, ``set_postfix``, ``close``."""

    disable = True

    def __init__(self, iterable: Iterable[Any] | None = None, *args: Any, **kwargs: Any) -> None:
        self.iterable = iterable
        self.n = 0
        self.total = kwargs.get("total")

    def __iter__(self) -> Iterator[Any]:
        return iter(self.iterable if self.iterable is not None else ())

    def __len__(self) -> int:
        return len(self.iterable) if self.iterable is not None else int(self.total or 0)  # type: ignore[arg-type]

    def __enter__(self) -> _NoBar:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def update(self, n: float = 1) -> None:
        self.n += n

    def set_postfix(self, *args: Any, **kwargs: Any) -> None:
        pass

    def set_postfix_str(self, *args: Any, **kwargs: Any) -> None:
        pass

    def set_description(self, *args: Any, **kwargs: Any) -> None:
        pass

    def write(self, s: str, *args: Any, **kwargs: Any) -> None:
        print(s)

    def refresh(self) -> None:
        pass

    def close(self) -> None:
        pass


class _LineBar(_NoBar):
    """Off a terminal: a progress line on stderr at most every ``every_s`` seconds (the first after ``every_s``),
    and a last one at ``close`` if any was printed; ``write`` prints a line (and counts as one)."""

    line_mode = True  # callers that print their own periodic lines off a terminal (fit's loss) test this
    disable = False

    def __init__(self, iterable: Iterable[Any] | None = None, *args: Any, desc: str | None = None,
                 total: float | None = None, initial: float = 0, unit: str = "it", every_s: float | None = None,
                 **kwargs: Any) -> None:
        if total is None and iterable is not None and hasattr(iterable, "__len__"):
            total = len(iterable)  # type: ignore[arg-type]
        super().__init__(iterable, total=total)
        self.n, self.desc, self.unit = initial, desc or "progress", unit
        self.every_s = LINE_EVERY_S if every_s is None else every_s
        self.t0 = self.t_last = time.monotonic()
        self.n0, self.lines, self.postfix = initial, 0, ""

    def __iter__(self) -> Iterator[Any]:
        for x in self.iterable if self.iterable is not None else ():
            yield x
            self.update(1)
        self.close()

    def update(self, n: float = 1) -> None:
        self.n += n
        if time.monotonic() - self.t_last >= self.every_s:
            self._line()

    def refresh(self) -> None:  # callers that set ``n`` themselves (downloads)
        if time.monotonic() - self.t_last >= self.every_s:
            self._line()

    def set_postfix(self, *args: Any, **kwargs: Any) -> None:
        self.postfix = ", ".join(f"{k}={v}" for k, v in kwargs.items())

    def write(self, s: str, file: Any = None, **kwargs: Any) -> None:  # as tqdm.write: stdout unless told
        print(s, file=file or sys.stdout, flush=True)
        self.t_last = time.monotonic()

    def _line(self, final: bool = False) -> None:
        dt = time.monotonic() - self.t0
        of = f"/{self.total:g}" if self.total else ""
        rate = (self.n - self.n0) / dt if dt > 0 else 0.0
        more = f", {self.postfix}" if self.postfix else ""
        print(f"{self.desc}: {self.n:g}{of} {self.unit}, {rate:.3g} {self.unit}/s, {dt:.0f} s"
              f"{' (done)' if final else ''}{more}", file=sys.stderr, flush=True)
        self.t_last, self.lines = time.monotonic(), self.lines + 1

    def close(self) -> None:
        if self.lines:
            self._line(final=True)
            self.lines = 0


def _on_terminal(stream: Any) -> bool:
    try:
        return bool(stream.isatty())
    except (AttributeError, ValueError):
        return False


def tqdm(iterable: Iterable[Any] | None = None, *args: Any, **kwargs: Any) -> Any:
    """``tqdm.tqdm(iterable, ...)`` on a terminal when tqdm is importable; off a terminal (``file``, default stderr)
    a ``_LineBar``; with ``disable=True`` (``--quiet``) or without tqdm a ``_NoBar`` (no output)."""
    if kwargs.get("disable") is True:
        return _NoBar(iterable, *args, **kwargs)
    if not _on_terminal(kwargs.get("file") or sys.stderr):
        kwargs.pop("disable", None)
        kwargs.pop("file", None)
        return _LineBar(iterable, *args, **kwargs)
    try:
        from tqdm import tqdm as bar
    except ImportError:
        return _NoBar(iterable, *args, **kwargs)
    return bar(iterable, *args, **kwargs)
