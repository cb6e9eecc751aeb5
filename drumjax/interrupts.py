"""Prompt, clean stops on SIGINT and SIGTERM for the command line.

Python runs signal handlers in the main thread between bytecodes, so a Ctrl-C during a long XLA
compile waits for the compile, and a KeyboardInterrupt that lands in a garbage-collector callback
is printed and dropped. Instead, :func:`install` blocks both signals in the main thread (and so in
every thread started after it) and a watcher thread takes them with ``sigtimedwait``. It waits for
any output commit in progress, runs the registered clean-ups (partial outputs, lock files), prints
one line and ends the process with 130 (SIGINT) or 143 (SIGTERM). Threads started before
:func:`install` (a BLAS pool) may still take the signal; Python's wake-up fd hands it on to the
watcher. Importing drumjax starts no XLA threads, so calling :func:`install` first in the
console entry point covers all of them.
"""

from __future__ import annotations

import contextlib
import os
import select
import signal
import sys
import threading

__all__ = ["install", "register", "unregister", "commit_section"]

_SIGNALS = (signal.SIGINT, signal.SIGTERM)
_cleanups: list = []
_commit = threading.Lock()
_installed = False


def register(fn) -> None:
    """Run ``fn()`` if the process is stopped by a signal (clean-ups run newest first)."""
    _cleanups.append(fn)


def unregister(fn) -> None:
    """Forget a clean-up registered with :func:`register`."""
    with contextlib.suppress(ValueError):
        _cleanups.remove(fn)


@contextlib.contextmanager
def commit_section():
    """A stretch (moving results into place) that a signal waits for instead of cutting short."""
    with _commit:
        yield


def _stop(signum: int) -> None:
    _commit.acquire()  # never released: the process ends here
    for fn in reversed(list(_cleanups)):
        with contextlib.suppress(Exception):
            fn()
    name = "interrupted (SIGINT)" if signum == signal.SIGINT else "terminated (SIGTERM)"
    try:
        sys.stderr.write(f"drumjax: {name}; partial results removed, earlier output untouched\n")
        sys.stderr.flush()
    finally:
        os._exit(128 + signum)


def _watch(read_fd: int) -> None:
    while True:
        info = signal.sigtimedwait(_SIGNALS, 0.2)
        if info is not None:
            _stop(info.si_signo)
        ready, _, _ = select.select([read_fd], [], [], 0)
        if ready:
            data = os.read(read_fd, 64)
            for b in data:
                if b in _SIGNALS:
                    _stop(b)


def install() -> None:
    """Route SIGINT and SIGTERM to a watcher thread that stops the process cleanly (see module)."""
    global _installed, _SIGNALS
    if _installed or threading.current_thread() is not threading.main_thread():
        return
    if not hasattr(signal, "sigtimedwait"):
        return  # not on macOS or Windows: Python's own KeyboardInterrupt handling stays
    # A shell starts background jobs with SIGINT ignored; like Python itself, keep it so.
    _SIGNALS = tuple(s for s in _SIGNALS if signal.getsignal(s) is not signal.SIG_IGN)
    if not _SIGNALS:
        return
    for s in _SIGNALS:
        signal.signal(s, lambda *_: None)
    r, w = os.pipe()
    os.set_blocking(w, False)
    signal.set_wakeup_fd(w, warn_on_full_buffer=False)
    signal.pthread_sigmask(signal.SIG_BLOCK, _SIGNALS)
    threading.Thread(target=_watch, args=(r,), name="drumjax-signals", daemon=True).start()
    _installed = True
