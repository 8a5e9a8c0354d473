"""Worker processes that do not outlive the command that started them, and SIGTERM taken as Ctrl-C.

A terminal's Ctrl-C reaches the whole process group, but ``kill PID``, ``timeout`` or a job scheduler
signal the parent alone, and ``kill -9`` lets it do nothing: its workers (detect, Monte Carlo, image
rendering) would run on under init. So each worker asks the kernel for SIGTERM when its parent dies
(Linux's PR_SET_PDEATHSIG; elsewhere nothing), and exits at once if the parent is already gone; and the
command line takes SIGTERM as Ctrl-C, so the same clean-up runs (temporaries removed, detect's
checkpoint written).
"""
from __future__ import annotations

import ctypes
import os
import signal
import sys
import threading
from contextlib import contextmanager

_PR_SET_PDEATHSIG = 1


class Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the main thread is, as Ctrl-C's KeyboardInterrupt would be."""


def die_with_parent(parent_pid: int | None) -> None:
    """In a worker: be sent SIGTERM when the parent (pid ``parent_pid``) dies, and let it end the worker
    (a forked one inherits the CLI's SIGTERM-as-Ctrl-C handler, under which it would hang); exit now if
    the parent is gone. None: not a worker (the work runs in the command's own process): nothing."""
    if parent_pid is None:
        return
    signal.signal(signal.SIGTERM, signal.SIG_DFL)
    if sys.platform.startswith("linux"):
        try:
            ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, int(signal.SIGTERM), 0, 0, 0)
        except (OSError, AttributeError):
            pass
    if os.getppid() != parent_pid:
        os._exit(1)


def sigterm_as_interrupt():
    """In the main thread of a command: SIGTERM raises :class:`Terminated`. Returns the handler it replaced
    (for :func:`restore_sigterm`), or None if it could not (not the main thread)."""
    def handler(signum, frame):
        raise Terminated()
    try:
        return signal.signal(signal.SIGTERM, handler)
    except ValueError:          # not the main thread (e.g. the CLI called from a test runner's thread)
        return None


def restore_sigterm(previous) -> None:
    """Put back the SIGTERM handler :func:`sigterm_as_interrupt` replaced (the CLI run in-process)."""
    if previous is not None:
        try:
            signal.signal(signal.SIGTERM, previous)
        except ValueError:
            pass


@contextmanager
def interrupts_held():
    """Hold Ctrl-C (SIGINT) and SIGTERM while the body runs and deliver them after it: for work a
    KeyboardInterrupt must not cut in two (a solution's renames and their undoing, io/outputs.py) and for
    imports that one breaks. trimesh's optional imports catch BaseException, so a Ctrl-C during them was
    lost (the command ran on); gtsam's module initialisation turns one into ImportError "initialization
    failed" (a traceback). Outside the main thread (where no handler can be set): nothing is held."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    got = []
    previous = {s: signal.signal(s, lambda signum, frame: got.append(signum)) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield
    finally:
        for s, handler in previous.items():
            signal.signal(s, signal.SIG_DFL if handler is None else handler)    # None: set outside Python
        for s in dict.fromkeys(got):
            signal.raise_signal(s)
