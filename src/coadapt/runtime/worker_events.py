"""The channel from local worker processes to the driver: their events (a ``started`` event
naming each worker's shard, then chunk progress) through a multiprocessing manager's queue,
and a watch that ends a worker (or the manager) once the driver is gone.

Progress is best effort: a manager that dies, even as it starts, stops the events, never the
run (``tests/experiment/test_shards.py``).
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue as queue_module
import signal
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from multiprocessing.managers import SyncManager
from typing import Any

from coadapt.runtime.jobs import Progress


def exit_with_parent(parent: int) -> None:
    """A worker's (or the manager's) initializer: exit once the driver ``parent`` is gone, so
    that a driver killed with SIGKILL leaves nothing training or waiting on its pipes.

    Ctrl-C reaches the terminal's whole process group; the driver alone handles it and stops
    its workers, so the workers ignore it (a worker's own ``KeyboardInterrupt`` would print a
    traceback from the pool's internals)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)

    def watch() -> None:
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


def reporter(events: Any) -> Callable[[dict[str, Any]], None]:
    """What a local worker reports its events with: ``events.put``, where a dead queue (its
    manager killed) or none (the manager died as it started) stops the events, never the
    shard."""

    def put(event: dict[str, Any]) -> None:
        if events is None:
            return
        try:
            events.put(event)
        except (OSError, EOFError):
            pass

    return put


@contextmanager
def progress_queue(progress: Progress | None) -> Iterator[Any]:
    """A manager queue that worker processes put chunk events on, pumped into ``progress``
    by a driver thread (None without ``progress``). A dead manager stops progress, never the
    run."""
    if progress is None:
        yield None
        return
    manager = SyncManager(ctx=mp.get_context("spawn"))
    try:
        manager.start(exit_with_parent, (os.getpid(),))
        serving = True
    except (EOFError, OSError):
        # The manager died before it could serve (killed as it started, out of memory): the
        # run goes on without events.
        serving = False
    if not serving:
        yield None
        return
    with manager:
        try:
            events = manager.Queue()
        except (EOFError, OSError):  # died just after starting
            events = None
        if events is None:
            yield None
            return
        stop = threading.Event()

        def deliver(block: bool) -> bool:
            try:
                event = events.get(timeout=0.2) if block else events.get_nowait()
            except queue_module.Empty:
                return block  # keep pumping; nothing left when draining
            except (EOFError, BrokenPipeError, ConnectionError):
                return False  # the manager is gone: progress stops, results still arrive
            progress(event)
            return True

        def pump() -> None:
            while not stop.is_set() and deliver(block=True):
                pass

        thread = threading.Thread(target=pump, daemon=True)
        thread.start()
        try:
            yield events
        finally:
            stop.set()
            thread.join()
            while deliver(block=False):  # what arrived after the pump stopped
                pass
