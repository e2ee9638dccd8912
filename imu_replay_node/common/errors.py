"""The package's user-facing error types and the one-line error contract of its command-line tools."""
from __future__ import annotations

import functools
import sys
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


def one_line_errors(main: Callable[..., int | None]) -> Callable[..., int]:
    """Decorate a CLI ``main``: user errors print ``<prog>: error: <message>`` and exit 2."""

    @functools.wraps(main)
    def wrapper(*args, **kwargs) -> int:
        prog = Path(sys.argv[0]).name if sys.argv and sys.argv[0] else main.__module__
        try:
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
    import os
    from pathlib import Path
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
