"""Ctrl-C that always stops a command.

Python raises ``KeyboardInterrupt`` wherever the main thread is when SIGINT arrives. Inside a
garbage-collector callback (JAX registers one) or a ``__del__`` method the exception is
printed as "Exception ignored" and dropped, and the command would run on to its end. The
handler here sees that case and raises the interrupt a moment later, outside the callback.
And an interrupt during a C extension's import (numpy's) comes back as an ``ImportError``
raised from it, which :func:`caused_by_an_interrupt` tells apart.
"""

from __future__ import annotations

import gc
import signal
from types import FrameType
from typing import Any

#: Seconds until an interrupt that arrived inside a callback is raised again.
RETRY_S = 0.05


def _inside_a_swallowing_call(frame: FrameType | None) -> bool:
    """Whether ``frame`` runs in a gc callback or a ``__del__``, which drop exceptions."""
    callbacks = {getattr(callback, "__code__", None) for callback in gc.callbacks}
    while frame is not None:
        if frame.f_code in callbacks or frame.f_code.co_name == "__del__":
            return True
        frame = frame.f_back
    return False


def _interrupt(signum: int, frame: FrameType | None) -> None:
    if _inside_a_swallowing_call(frame):
        signal.setitimer(signal.ITIMER_REAL, RETRY_S)  # SIGALRM comes back here
        return
    raise KeyboardInterrupt


def caused_by_an_interrupt(exc: BaseException) -> bool:
    """Whether ``exc`` was raised while handling, or from, a ``KeyboardInterrupt``."""
    seen: set[int] = set()
    cause: BaseException | None = exc
    while cause is not None and id(cause) not in seen:
        if isinstance(cause, KeyboardInterrupt):
            return True
        seen.add(id(cause))
        cause = cause.__cause__ or cause.__context__
    return False


#: The handlers :func:`install` replaced, put back by :func:`uninstall`.
_previous: dict[int, Any] = {}


def install() -> None:
    """Make SIGINT stop the command even when it lands in a callback. A SIGINT that is not
    Python's default (ignored, as in a background job, or someone's own handler) is left as
    it is, as on a platform without ``setitimer``."""
    if not hasattr(signal, "setitimer") or _previous:
        return
    if signal.getsignal(signal.SIGINT) is not signal.default_int_handler:
        return
    for signum in (signal.SIGINT, signal.SIGALRM):
        _previous[signum] = signal.signal(signum, _interrupt)


def uninstall() -> None:
    """Drop a pending re-raise (the command has stopped: its interrupt was handled) and put
    back the handlers :func:`install` replaced (``main`` may run inside another program, a
    test runner say)."""
    if not _previous:
        return
    signal.setitimer(signal.ITIMER_REAL, 0)
    for signum, handler in _previous.items():
        signal.signal(signum, handler)
    _previous.clear()
