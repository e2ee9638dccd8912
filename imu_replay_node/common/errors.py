"""The package's user-facing error types and the one-line error contract of its command-line tools."""
from __future__ import annotations

import functools
import os
import signal
import sys
import threading
from pathlib import Path
from collections.abc import Callable


class LogFormatError(ValueError):
    """A log file is missing or does not have the expected layout.

    The message has the form ``"<file>: field '<name>': expected <what>, got <what>"``.
    """

    def __init__(self, path: str | Path, field: str | None, message: str):
        self.path = Path(path)
        self.field = field
        where = f"{self.path}: field '{field}': " if field else f"{self.path}: "
        super().__init__(where + message)


class ParameterError(ValueError):
    """A calibration or filter parameter is missing or invalid; the message names it and what was expected."""


#: Errors a command-line tool reports as one line (no traceback) with exit status 2.
USER_ERRORS = (LogFormatError, ParameterError)


#: How long a Ctrl-C that arrived inside a finalizer waits before it is delivered again, s.
INTERRUPT_RETRY_SECONDS = 0.05


class _Interruptible:
    """Python's Ctrl-C (KeyboardInterrupt) while a tool runs, except inside a finalizer
    (``__del__``, such as llvmlite's while numba compiles): an exception raised there is printed as
    "Exception ignored" and lost, and the tool would carry on as if never interrupted. There the
    interrupt is owed and SIGINT sent again a moment later (again while still inside one); should
    the tool end first, leaving the block raises it. Installed only in the main thread over
    Python's default handler (else nothing changes)."""

    def __enter__(self) -> _Interruptible:
        self._owed = self._armed = False
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._own = (threading.current_thread() is threading.main_thread()
                     and signal.getsignal(signal.SIGINT) is signal.default_int_handler)
        if self._own:
            signal.signal(signal.SIGINT, self._on_sigint)
        return self

    def _resend(self) -> None:
        if not self._stop.wait(INTERRUPT_RETRY_SECONDS):
            self._armed = False
            os.kill(os.getpid(), signal.SIGINT)

    def _on_sigint(self, signum, frame) -> None:
        f = frame
        while f is not None:
            if f.f_code.co_name == "__del__":
                self._owed = True
                if not self._armed:
                    self._armed = True
                    self._thread = threading.Thread(target=self._resend, daemon=True)
                    self._thread.start()
                return
            f = f.f_back
        self._owed = False
        raise KeyboardInterrupt

    def __exit__(self, kind, value, tb) -> None:
        if not self._own:
            return
        signal.signal(signal.SIGINT, signal.SIG_IGN)     # a resend still on its way must not land after
        self._stop.set()
        if self._thread is not None:
            self._thread.join()
        signal.signal(signal.SIGINT, signal.default_int_handler)
        if self._owed and kind is None:
            raise KeyboardInterrupt


def one_line_errors(main: Callable[..., int | None]) -> Callable[..., int]:
    """Decorate a CLI ``main``: user errors print ``<prog>: error: <message>`` and exit 2; Ctrl-C
    prints ``<prog>: interrupted`` and exits 130 (also when it lands in a finalizer)."""

    @functools.wraps(main)
    def wrapper(*args, **kwargs) -> int:
        prog = Path(sys.argv[0]).name if sys.argv and sys.argv[0] else main.__module__
        try:
            with _Interruptible():
                return main(*args, **kwargs) or 0
        except USER_ERRORS as exc:
            print(f"{prog}: error: {exc}", file=sys.stderr)
            raise SystemExit(2) from None
        except KeyboardInterrupt:
            # Ctrl-C: one line and the shell's status for SIGINT (128 + 2); outputs are written under
            # temporary names and renamed when complete, so nothing half-written is left behind
            print(f"{prog}: interrupted", file=sys.stderr)
            raise SystemExit(130) from None
        except OSError as exc:
            # an output the early checks could not foresee (disk full, file system gone read-only)
            where = f"{exc.filename}: " if exc.filename else ""
            print(f"{prog}: error: {where}{exc.strerror or exc}", file=sys.stderr)
            raise SystemExit(2) from None

    return wrapper


def replace_text(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` under a temporary name in the same folder, renamed into place: an
    existing file is replaced whole or not at all."""
    path = Path(path)
    partial = path.with_name(f".{path.name}.partial")
    try:
        partial.write_text(text)
        partial.replace(path)
    finally:
        partial.unlink(missing_ok=True)


def check_new_path(path, what: str, kind: str = "file", replace_flag: str = "", replace: bool = False) -> None:
    """Fail early, with one line (:class:`ParameterError` naming the option ``what``), if a new
    ``kind`` ("file" or "folder") cannot be created at ``path``: it exists (never overwritten),
    lies under a file, or its nearest existing folder is read-only or not writable. Creates nothing.

    ``replace_flag`` (such as ``--force``) names the option that lets an existing file be replaced,
    and the message offers it; with ``replace`` (that option given) an existing file, or a dangling
    symlink, passes, and anything else that exists (a folder) is still refused."""
    import errno
    path = Path(path)
    if path.exists() or path.is_symlink():
        replaceable = path.is_file() or not path.exists()
        if replace and not replaceable:
            raise ParameterError(f"{what} {path}: is not a file; expected a file for {replace_flag} to replace")
        if not replace:
            offer = f", or {replace_flag} to replace it" if replace_flag and replaceable else ""
            raise ParameterError(f"{what} {path}: already exists; refusing to overwrite it "
                                 f"(expected a new path{offer})")
    for parent in path.parents:
        if parent.exists():
            if not parent.is_dir():
                raise ParameterError(f"{what} {path}: lies under {parent}, which is a file; expected a new "
                                     f"{kind} path")
            try:
                read_only = bool(os.statvfs(parent).f_flag & os.ST_RDONLY)
            except OSError:
                read_only = False
            if read_only:
                raise ParameterError(f"{what} {path}: cannot create it in {parent} "
                                     f"({os.strerror(errno.EROFS).lower()})")
            if not os.access(parent, os.W_OK | os.X_OK):
                raise ParameterError(f"{what} {path}: cannot create it in {parent} (permission denied)")
            break
