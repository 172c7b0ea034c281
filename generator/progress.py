"""``tqdm`` progress bars where tqdm is installed (the ``render`` and ``train`` extras), silent no-op bars where it
is not: the reader's commands (``verify``, ``migrate``, ``export-bop``) run on the core install (``pip install .``:
numpy, Pillow, OpenEXR)."""

from __future__ import annotations

from collections.abc import Iterable, Iterator
from typing import Any

__all__ = ["tqdm"]


class _NoBar:
    """What these commands use of a tqdm bar, doing nothing: iteration, ``update``, ``set_postfix``, ``close``."""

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


def tqdm(iterable: Iterable[Any] | None = None, *args: Any, **kwargs: Any) -> Any:
    """``tqdm.tqdm(iterable, ...)`` when tqdm is importable, else a ``_NoBar`` (no output)."""
    try:
        from tqdm import tqdm as bar
    except ImportError:
        return _NoBar(iterable, *args, **kwargs)
    return bar(iterable, *args, **kwargs)
