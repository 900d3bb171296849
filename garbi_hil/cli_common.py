"""What every garbi-* command shares: one-line errors and exit codes instead of tracebacks,
one way to save a file atomically (``atomic_save``) and one to read a small one safely
(``read_regular_file``)."""

from __future__ import annotations

import argparse
import contextlib
import errno
import fcntl
import math
import os
import re
import stat
import sys
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO

EXIT_OK, EXIT_FAILURE, EXIT_USAGE, EXIT_NO_LINK = 0, 1, 2, 3


class CommandError(Exception):
    """An expected failure: printed as one line, exits with ``code``."""

    def __init__(self, message: str, code: int = EXIT_USAGE):
        super().__init__(message)
        self.code = code


class OneLineParser(argparse.ArgumentParser):
    """argparse, but a usage error is one line on stderr and exit code 2."""

    def error(self, message: str):  # noqa: D401 - argparse API
        self.exit(EXIT_USAGE, f"{self.prog}: error: {message} (see --help)\n")


def fail(prog: str, message: str, code: int) -> int:
    print(f"{prog}: error: {message}", file=sys.stderr)
    return code


def _number(text: str, convert, accept, requirement: str):
    try:
        value = convert(text)
    except ValueError:
        kind = "an integer" if convert is int else "a number"
        raise argparse.ArgumentTypeError(f"not {kind}: {text!r}") from None
    if not accept(value):
        raise argparse.ArgumentTypeError(f"must be {requirement}, got {text}")
    return value


def positive_int(text: str) -> int:
    return _number(text, int, lambda v: v >= 1, "a positive integer")


def positive_float(text: str) -> float:
    return _number(text, float, lambda v: math.isfinite(v) and v > 0.0, "a positive number")


def non_negative_float(text: str) -> float:
    return _number(text, float, lambda v: math.isfinite(v) and v >= 0.0,
                   "a non-negative number")


def unit_interval(text: str) -> float:
    return _number(text, float, lambda v: 0.0 <= v < 1.0, "in [0, 1)")


# ---------------------------------------------------------------------------------------
# Atomic saves
# ---------------------------------------------------------------------------------------

TEMP_MARK = ".saving-"
"""Temporary files are ``.NAME.saving-XXXXXXXX.tmp`` next to the target NAME."""


class UnsafeSaveTarget(OSError):
    """The path to save to exists and is not a regular file (a FIFO, a device node, a
    socket, a directory): saving would replace it. The message says what it is."""


def _kind(mode: int) -> str | None:
    for test, name in ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"),
                       (stat.S_ISCHR, "a character device"), (stat.S_ISBLK, "a block device"),
                       (stat.S_ISSOCK, "a socket")):
        if test(mode):
            return name
    return None if stat.S_ISREG(mode) else "not a regular file"


def save_target(path: str | os.PathLike) -> Path:
    """The file a save to ``path`` writes: ``path`` itself, or the file a symbolic link at
    ``path`` points to (the link is kept). Raises UnsafeSaveTarget if that exists and is not
    a regular file, so that a save never replaces a device node, a FIFO or a directory."""
    path = Path(path)
    target = Path(os.path.realpath(path)) if path.is_symlink() else path
    try:
        mode = os.stat(target).st_mode
    except FileNotFoundError:
        return target
    except OSError as exc:
        raise UnsafeSaveTarget(exc.errno, f"{path}: cannot check it ({exc.strerror})") from exc
    kind = _kind(mode)
    if kind is not None:
        raise UnsafeSaveTarget(f"{path} exists and is {kind}, not a regular file; "
                               "refusing to replace it")
    return target


def _temp_pattern(name: str) -> re.Pattern[str]:
    # tempfile.mkstemp puts 8 characters from [a-z0-9_] between prefix and suffix
    return re.compile(re.escape(f".{name}{TEMP_MARK}") + r"[a-z0-9_]{8}\.tmp")


def remove_stale_temporaries(target: Path) -> list[Path]:
    """Delete the temporary files that killed saves of ``target`` left in its folder.

    A saver holds an exclusive ``flock`` on its temporary file for as long as it writes;
    the kernel drops the lock when the process dies. A temporary whose lock can be taken
    is therefore stale. Returns the files removed."""
    pattern = _temp_pattern(target.name)
    folder = target.parent
    removed = []
    try:
        names = [n for n in os.listdir(folder) if pattern.fullmatch(n)]
    except OSError:
        return removed
    for name in names:
        path = folder / name
        try:
            fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK)
        except OSError:
            continue
        try:
            if not stat.S_ISREG(os.fstat(fd).st_mode):
                continue
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                continue  # a live saver holds it
            try:
                if os.stat(path, follow_symlinks=False).st_ino == os.fstat(fd).st_ino:
                    path.unlink()
                    removed.append(path)
            except OSError:
                pass
        finally:
            os.close(fd)
    return removed


def _locked_temporary(target: Path) -> tuple[int, Path]:
    """A new temporary file next to ``target``, created and exclusively locked."""
    for _ in range(100):
        fd, name = tempfile.mkstemp(dir=target.parent, prefix=f".{target.name}{TEMP_MARK}",
                                    suffix=".tmp")
        tmp = Path(name)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            # a cleaner may have removed it between mkstemp and flock
            if os.stat(tmp, follow_symlinks=False).st_ino == os.fstat(fd).st_ino:
                return fd, tmp
        except OSError:
            pass
        os.close(fd)
    raise OSError(f"cannot create a temporary file next to {target}")  # pragma: no cover


@contextlib.contextmanager
def atomic_save(path: str | os.PathLike, mode: str = "wb", *, durable: bool = True,
                **open_kwargs) -> Iterator[IO]:
    """Write a file atomically: ``with atomic_save(path) as handle: handle.write(...)``.

    The data goes to ``.NAME.saving-XXXXXXXX.tmp`` in the target's folder, is flushed (and,
    if ``durable``, fsynced with its folder, so that it survives a power cut: policies and
    recovered logs; exports that can be made again skip that cost) and is renamed over the
    target only when the block ends without an exception; readers see the old file or the
    new one, never half of one. The target must be a
    regular file or not exist (UnsafeSaveTarget otherwise, checked again just before the
    rename); a symbolic link is followed and kept. Stale temporaries of the same target,
    left by a saver that was killed, are removed first (see remove_stale_temporaries). On
    an exception the temporary file is removed and nothing else changes."""
    if "w" not in mode:
        raise ValueError("atomic_save writes: mode must contain 'w'")
    target = save_target(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    remove_stale_temporaries(target)
    fd, tmp = _locked_temporary(target)
    try:
        with os.fdopen(fd, mode, closefd=False, **open_kwargs) as handle:
            yield handle
            handle.flush()
            if durable:
                os.fsync(fd)
        save_target(target)  # still safe to replace?
        os.replace(tmp, target)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    finally:
        os.close(fd)  # releases the lock
    if not durable:
        return
    try:  # make the rename itself durable
        dir_fd = os.open(target.parent, os.O_RDONLY | os.O_DIRECTORY)
    except OSError:
        return
    try:
        os.fsync(dir_fd)
    except OSError:
        pass
    finally:
        os.close(dir_fd)


def prepare_out(out: Path) -> None:
    """Create ``--out`` and prove it is writable before any long work starts."""
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / ".write-test"
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as exc:
        raise CommandError(f"cannot write to --out {out}: {exc.strerror or exc}") from exc


# ---------------------------------------------------------------------------------------
# Bounded reads
# ---------------------------------------------------------------------------------------

class UnreadableFile(OSError):
    """A file that ``read_regular_file`` refuses. The message says why, and ``why`` is one
    of ``missing``, ``not regular`` (a directory, FIFO, device or socket), ``too large``,
    ``error`` (any other I/O error)."""

    def __init__(self, message: str, why: str):
        super().__init__(message)
        self.why = why


def read_regular_file(path: str | os.PathLike, limit: int) -> bytes:
    """The bytes of ``path`` (a symbolic link is followed) if it is a regular file of at
    most ``limit`` bytes, else UnreadableFile.

    The file is opened without blocking, so a FIFO cannot hang the caller, and checked on
    the open descriptor (``fstat``), so it cannot be swapped between check and read; a file
    over the limit (a link to a huge or sparse file) is refused without reading it, and at
    most ``limit + 1`` bytes are ever read, so one that grows meanwhile is refused too."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError as exc:
        why = {errno.ENOENT: "missing", errno.ENXIO: "not regular"}.get(exc.errno, "error")
        raise UnreadableFile(f"{path}: {exc.strerror or exc}", why) from exc  # ENXIO: socket
    try:
        info = os.fstat(fd)
        kind = _kind(info.st_mode)
        if kind is not None:
            raise UnreadableFile(f"{path} is {kind}, not a regular file", "not regular")
        if info.st_size > limit:
            raise UnreadableFile(f"{path}: {info.st_size:,} bytes, over the limit of "
                                 f"{limit:,}", "too large")
        chunks, size = [], 0
        while size <= limit:
            chunk = os.read(fd, min(1 << 20, limit + 1 - size))
            if not chunk:
                return b"".join(chunks)
            chunks.append(chunk)
            size += len(chunk)
        raise UnreadableFile(f"{path}: grew over the limit of {limit:,} bytes while read",
                             "too large")
    except UnreadableFile:
        raise
    except OSError as exc:
        raise UnreadableFile(f"{path}: {exc.strerror or exc}", "error") from exc
    finally:
        os.close(fd)
