"""One way to take over Ctrl-C and SIGTERM for a while (``relay launch``, ``relay experiment``).

Pure standard library. Inside :func:`interrupts_handled` both signals call ``handler``
instead of their usual handlers; afterwards those come back, swapped with both signals
blocked, since a signal landing between the two restores would run the first one restored
and leave the other one ours.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Callable, Iterator
from typing import Any

INTERRUPTS = (signal.SIGINT, signal.SIGTERM)


@contextlib.contextmanager
def interrupts_handled(handler: Callable[[], Any]) -> Iterator[None]:
    """SIGINT and SIGTERM call ``handler()`` inside the block (main thread only: elsewhere
    signals are the main thread's anyway, and the block changes nothing)."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.signal(sig, lambda _signum, _frame: handler())
                for sig in INTERRUPTS}
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_BLOCK, INTERRUPTS)
        try:
            for sig, old in previous.items():
                signal.signal(sig, signal.SIG_DFL if old is None else old)
        finally:
            signal.pthread_sigmask(signal.SIG_UNBLOCK, INTERRUPTS)
