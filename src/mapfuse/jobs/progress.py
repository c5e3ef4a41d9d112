"""How a job reports while it runs: a progress bar per stage and status lines, both optional (silent by default)."""

from __future__ import annotations

from typing import Callable, ContextManager, Protocol


class Bar(Protocol):
    def update(self, n: int = 1) -> object: ...


# progress(total, stage) -> a context manager giving a bar with update(n); tqdm(total=..., desc=...) fits
Progress = Callable[[int, str], ContextManager[Bar]]
Report = Callable[[str], None]


class _SilentBar:
    def update(self, n: int = 1) -> None:
        return None

    def __enter__(self) -> _SilentBar:
        return self

    def __exit__(self, *exc) -> None:
        return None


def silent_progress(total: int, stage: str) -> _SilentBar:
    return _SilentBar()


def silent_report(message: str) -> None:
    return None
