"""Ctrl-C and termination signals for the command line: one line, exit 128 + signal, no
traceback, no crash and no partial output, at any moment from the first import to the last write.

Python runs signal handlers only in the main thread and only between bytecodes, so a SIGINT
that arrives while XLA compiles (C++, seconds) would be handled late, and a KeyboardInterrupt
raised into JAX's machinery can leave compiled code torn down mid-flight (the process then dies
of SIGSEGV at exit). Instead :func:`install` blocks the signals in the main thread (threads
started later, XLA's included, inherit the mask) and waits for them in a small daemon thread
with ``signal.sigwait``. On a signal that thread waits for a commit in progress to finish (the
output folder is swapped in under :data:`COMMIT_LOCK`, so it is either complete or absent),
removes the temporary folders registered with :func:`register`, prints one line and ends the
process with ``os._exit`` (no interpreter teardown, no XLA destructors).

The library never installs anything: only ``granjax.cli.main`` calls :func:`install`.
"""

from __future__ import annotations

import os
import shutil
import signal
import threading

__all__ = ["COMMIT_LOCK", "install", "register", "unregister", "child_preexec"]

COMMIT_LOCK = threading.RLock()
_PENDING: set = set()
_PENDING_LOCK = threading.Lock()
_SIGNALS = tuple(s for s in (getattr(signal, n, None) for n in ("SIGINT", "SIGTERM", "SIGHUP"))
                 if s is not None)
_installed = False


def register(path) -> None:
    """A temporary path to remove if the process is interrupted before :func:`unregister`."""
    with _PENDING_LOCK:
        _PENDING.add(str(path))


def unregister(path) -> None:
    with _PENDING_LOCK:
        _PENDING.discard(str(path))


def _cleanup() -> None:
    with _PENDING_LOCK:
        paths = list(_PENDING)
    for p in paths:
        if os.path.isdir(p) and not os.path.islink(p):
            shutil.rmtree(p, ignore_errors=True)
        else:
            try:
                os.unlink(p)
            except OSError:
                pass


def _wait() -> None:
    while True:
        sig = signal.sigwait(set(_SIGNALS))
        with COMMIT_LOCK:  # never between the renames of an output swap
            _cleanup()
            name = "interrupted" if sig == signal.SIGINT else f"stopped by {signal.Signals(sig).name}"
            try:
                os.write(2, f"\ngranjax: {name} (no output written)\n".encode())
            except OSError:
                pass
            os._exit(128 + int(sig))


def install() -> bool:
    """Route SIGINT/SIGTERM/SIGHUP to the clean-exit thread (idempotent; main thread only)."""
    global _installed
    if _installed or threading.current_thread() is not threading.main_thread():
        return _installed
    if not hasattr(signal, "pthread_sigmask"):  # pragma: no cover - non-POSIX
        return False
    signal.pthread_sigmask(signal.SIG_BLOCK, _SIGNALS)
    threading.Thread(target=_wait, name="granjax-signals", daemon=True).start()
    _installed = True
    return True


def child_preexec() -> None:
    """``preexec_fn`` for child processes of a process that called :func:`install`: the
    signal mask is inherited across fork and exec, so children would ignore Ctrl-C."""
    signal.pthread_sigmask(signal.SIG_UNBLOCK, _SIGNALS)

