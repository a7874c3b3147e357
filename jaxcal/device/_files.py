"""Writing files that must survive whatever stops a session: flush and fsync, a check of
the output directory, and holding a Ctrl-C until a row is both written and counted."""

from __future__ import annotations

import contextlib
import os
import signal
import threading

from ..errors import InputError


def _fsync(f):
    f.flush()
    try:
        os.fsync(f.fileno())
    except OSError:  # not every file supports fsync (pipes); flushing is what matters most
        pass


def _check_out_dir(path):
    d = os.path.dirname(os.path.abspath(path))
    if not os.path.isdir(d):
        raise InputError(f"{path}: the directory {d} does not exist; create it or choose another --out")


@contextlib.contextmanager
def _ctrl_c_after():
    """Hold a Ctrl-C (SIGINT) that arrives inside the block until it ends, then deliver it:
    rows written and rows counted never disagree. (Only the main thread can set a
    handler; elsewhere, or with SIGINT ignored, the block runs as it is.)"""
    if threading.current_thread() is not threading.main_thread() or signal.getsignal(signal.SIGINT) in (
            signal.SIG_IGN, None):
        yield
        return
    held = []
    previous = signal.signal(signal.SIGINT, lambda *a: held.append(a))
    try:
        yield
    finally:
        signal.signal(signal.SIGINT, previous)
    if held:  # deliver it as the handler in place would have
        if callable(previous):
            previous(*held[0])  # Python's own raises KeyboardInterrupt
        else:
            raise KeyboardInterrupt
