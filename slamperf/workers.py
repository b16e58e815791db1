"""Worker processes that leave Ctrl-C to their parent.

A terminal's Ctrl-C sends SIGINT to the whole foreground process group: every worker of a
``multiprocessing`` pool gets it too and prints its own ``KeyboardInterrupt`` traceback, even
while it is still importing. Workers started inside :func:`sigint_to_parent_only` inherit a
blocked SIGINT through fork and ``exec`` (Python never unblocks it), so only the parent sees
the interrupt; it then leaves its ``with Pool`` block, whose ``terminate()`` stops them with
SIGTERM, quietly.
"""

from __future__ import annotations

import contextlib
import signal
from collections.abc import Iterator


@contextlib.contextmanager
def sigint_to_parent_only() -> Iterator[None]:
    """Start worker processes inside this block (main thread only).

    A Ctrl-C meanwhile is not lost but deferred to the end of the block: raised in the middle
    of ``Pool()``, it would leave a worker that never gets its start-up data (and prints
    ``EOFError``). Only the calling thread blocks SIGINT; the parent's other threads (OpenBLAS,
    OpenCV) take it for the recording handler. Ignoring SIGINT instead would lose it: a thread
    that does not block it dequeues and discards it. multiprocessing's resource tracker unblocks
    SIGINT in the caller whenever it starts, so it is started first.
    """
    from multiprocessing import resource_tracker

    received: list[int] = []
    resource_tracker.ensure_running()
    previous = signal.signal(signal.SIGINT, lambda signum, frame: received.append(signum))
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGINT})
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGINT})
        signal.signal(signal.SIGINT, previous)
    if received:
        raise KeyboardInterrupt
