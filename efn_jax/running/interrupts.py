"""Ctrl-C (SIGINT) and SIGTERM during a long run: the first asks the run to stop where it keeps its work, the second
exits at once.

    with interrupts.Interrupts(exit_at_once=True) as stop:
        for chunk in chunks:
            carry = step(carry)                # a compiled program: seconds
            stop.unsaved(True)                 # work since the last checkpoint
            if stop.requested:
                save(carry); return "interrupted"

The first signal sets ``requested`` where there is unsaved work (``unsaved(True)``); the loop checks it at its next
safe point (a training epoch's chunk boundary), saves and returns. Where nothing would be lost (before the first
trained step, after a checkpoint, while a bank is collected or the final evaluation compiles) the first signal
already ends the run. Ending the run: with ``exit_at_once`` (the command lines) the registered clean-ups run (e.g.
removing a half-written bank), stdout and stderr are flushed and the process exits with status 130 at once, without
a traceback, whatever the main thread is doing; without it (a library call, a notebook) ``KeyboardInterrupt`` is
raised in the main thread when it next runs Python.

Why a thread: Python runs a signal handler only when the main thread returns to the interpreter, which it does not
do while it waits for a compiled XLA program (or compiles one). The C-level handler also writes the signal's number
to a wakeup pipe (``signal.set_wakeup_fd``); a watcher thread blocked on that pipe acts on it at once.
"""
from __future__ import annotations

import _thread
import contextlib
import os
import signal
import sys
import threading
from typing import Callable

EXIT_STATUS = 130  # 128 + SIGINT, what a shell reports for a process Ctrl-C ended
SIGNALS = (signal.SIGINT, signal.SIGTERM)


def _say(text: str) -> None:
    """One message on stderr without Python's buffered streams (their locks may be held by the main thread)."""
    try:
        os.write(2, (text + "\n").encode())
    except OSError:
        pass


class Interrupts:
    """The run's interrupt state (module docstring). ``requested``: a signal asked the run to stop at its next safe
    point. Entering installs the handlers (from the main thread; elsewhere signals are left alone), leaving restores
    the previous ones."""

    def __init__(self, exit_at_once: bool = False, signals=SIGNALS, say: Callable[[str], None] = _say):
        self.exit_at_once, self.signals, self.say = exit_at_once, tuple(signals), say
        self.requested = False
        self._unsaved = False
        self._count = 0
        self._cleanups: list[Callable[[], None]] = []
        self._installed = self._ending = self._raise = False

    def unsaved(self, flag: bool) -> None:
        """Whether the run holds work a stop would lose (set after a trained chunk, cleared after a checkpoint)."""
        self._unsaved = bool(flag)

    @contextlib.contextmanager
    def cleanup(self, fn: Callable[[], None]):
        """Runs ``fn`` if the run ends on a signal inside this block (e.g. removing a directory being written)."""
        self._cleanups.append(fn)
        try:
            yield
        finally:
            self._cleanups.remove(fn)

    # ------------------------------------------------------------------ the handlers
    def __enter__(self):
        if threading.current_thread() is not threading.main_thread():
            return self
        self._read, self._write = os.pipe()
        os.set_blocking(self._write, False)
        self._old = {s: signal.signal(s, self._python_handler) for s in self.signals}
        self._old_fd = signal.set_wakeup_fd(self._write, warn_on_full_buffer=False)
        self._thread = threading.Thread(target=self._watch, name="interrupts", daemon=True)
        self._thread.start()
        self._installed = True
        return self

    def __exit__(self, *exc):
        if not self._installed:
            return
        signal.set_wakeup_fd(self._old_fd)
        for s, handler in self._old.items():
            signal.signal(s, handler)
        os.close(self._write)  # the watcher reads end of file and returns
        self._thread.join(timeout=5)
        os.close(self._read)
        self._installed = False

    def _python_handler(self, signum, frame) -> None:
        """Python's own handler, in the main thread: the watcher thread acts on the signal; this one only keeps
        Python from raising KeyboardInterrupt, except where the watcher asked for it (``exit_at_once`` off)."""
        if self._raise:
            self._raise = False
            raise KeyboardInterrupt

    def _watch(self) -> None:
        while True:
            try:
                data = os.read(self._read, 64)
            except OSError:
                return
            if not data:
                return
            for signum in data:
                if signum in self.signals and not self._ending:
                    self._on_signal(signum)

    def _on_signal(self, signum: int) -> None:
        self._count += 1
        name = signal.Signals(signum).name
        if self._count == 1 and self._unsaved:
            self.requested = True
            self.say(f"\n{name}: stopping at the next chunk boundary to save a checkpoint "
                     "(send it again to quit at once, keeping the last checkpoint)")
            return
        self.say(f"\n{name}: stopping now" + ("" if self._count > 1 else " (nothing to save)"))
        self._end()

    def _end(self) -> None:
        self._ending = True  # not ``requested``: the main thread must not act on a stop this thread carries out
        if not self.exit_at_once:
            self.requested = self._raise = True
            _thread.interrupt_main()  # the main thread's handler raises KeyboardInterrupt
            return
        for fn in list(self._cleanups):
            try:
                fn()
            except Exception:  # noqa: BLE001 - exiting regardless
                pass
        # flushed from a helper thread: the main thread may hold a stream's lock (a write blocked on a full pipe)
        flusher = threading.Thread(target=_flush, daemon=True)
        flusher.start()
        flusher.join(timeout=1)
        os._exit(EXIT_STATUS)


def _flush() -> None:
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except Exception:  # noqa: BLE001 - exiting regardless
            pass
