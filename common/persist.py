"""Files that must survive a crash: atomic JSON snapshots and durably appended JSON lines; and
files named by someone else (a remote operator): a plain name inside one folder, read without
following links or blocking and never beyond a cap, written atomically without following links."""

from __future__ import annotations

import errno
import json
import os
import re
import secrets
import stat
import tempfile
import time
from pathlib import Path
from typing import Any

# A name of a file inside a folder: no separator, no "..", not hidden (temp files are), no NUL
# or control characters; the length is far below NAME_MAX.
PLAIN_NAME = re.compile(r"[A-Za-z0-9_][A-Za-z0-9_.+-]{0,127}")
_READ_CHUNK = 1 << 16


class ForbiddenFileError(OSError):
    """The name is not a plain name, or the file is not a regular one (a link, FIFO, device or
    folder): never opened, never written."""


class FileTooLargeError(OSError):
    """The file holds more bytes than the caller allows."""


def is_plain_name(name: str) -> bool:
    return PLAIN_NAME.fullmatch(name) is not None


def _plain(name: str) -> str:
    if not is_plain_name(name):
        raise ForbiddenFileError(errno.EPERM, "not a plain file name", name)
    return name


def _open_folder(folder: Path) -> int:
    return os.open(folder, os.O_RDONLY | os.O_DIRECTORY | os.O_CLOEXEC)


def write_json_atomic(path: Path, document: Any) -> None:
    """Write atomically (temp file in the folder, fsync, rename): a crash never leaves half."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        text = json.dumps(document)  # one write: json.dump writes chunk by chunk, far slower
        with os.fdopen(fd, "w") as handle:
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_folder(path.parent)


def append_json_line(path: Path, document: Any) -> None:
    """Append one JSON line and fsync it, so a record acknowledged is a record kept. A write
    that fails part way (a full disk) is cut off again, so the file never holds half a line:
    the caller may append the same record whole once there is room."""
    path.parent.mkdir(parents=True, exist_ok=True)
    line = (json.dumps(document) + "\n").encode()
    fd = os.open(path, os.O_WRONLY | os.O_APPEND | os.O_CREAT | os.O_CLOEXEC, 0o644)
    try:
        size = os.fstat(fd).st_size
        try:
            written = 0
            while written < len(line):
                written += os.write(fd, line[written:])
            os.fsync(fd)
        except OSError:
            os.ftruncate(fd, size)
            raise
    finally:
        os.close(fd)


def read_regular_file_in(folder: Path, name: str, max_bytes: int) -> bytes:
    """The bytes of `folder/name`, a plain name. Opened without following a link (O_NOFOLLOW)
    and without waiting for a FIFO's writer (O_NONBLOCK); read only if fstat says it is a
    regular file, and never beyond max_bytes + 1 bytes (a /proc file claims to be empty).
    FileNotFoundError, ForbiddenFileError, FileTooLargeError or another OSError."""
    _plain(name)
    folder_fd = _open_folder(folder)
    try:
        # Looked at first, so that a device or FIFO is not even opened; fstat below decides.
        if not stat.S_ISREG(os.stat(name, dir_fd=folder_fd, follow_symlinks=False).st_mode):
            raise ForbiddenFileError(errno.EPERM, "not a regular file", name)
        flags = os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC
        try:
            fd = os.open(name, flags, dir_fd=folder_fd)
        except OSError as exc:
            if exc.errno == errno.ELOOP:
                raise ForbiddenFileError(errno.ELOOP, "a symbolic link", name) from None
            raise
    finally:
        os.close(folder_fd)
    try:
        if not stat.S_ISREG(os.fstat(fd).st_mode):
            raise ForbiddenFileError(errno.EPERM, "not a regular file", name)
        chunks: list[bytes] = []
        left = max_bytes + 1
        while left > 0:
            chunk = os.read(fd, min(left, _READ_CHUNK))
            if not chunk:
                break
            chunks.append(chunk)
            left -= len(chunk)
    finally:
        os.close(fd)
    if left <= 0:
        raise FileTooLargeError(errno.EFBIG, f"more than {max_bytes} bytes", name)
    return b"".join(chunks)


def write_text_atomic_in(folder: Path, name: str, text: str) -> None:
    """Write `folder/name`, a plain name, atomically: a fresh temp file in the folder (O_EXCL,
    O_NOFOLLOW), fsync, rename over the name (which replaces a link, never follows it), fsync
    the folder. The folder itself may be made, never its parents."""
    _plain(name)
    folder.mkdir(exist_ok=True)
    folder_fd = _open_folder(folder)
    try:
        temp = f".{name}.{secrets.token_hex(4)}.tmp"
        flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC
        fd = os.open(temp, flags, 0o600, dir_fd=folder_fd)
        try:
            with os.fdopen(fd, "w", encoding="utf-8") as handle:
                handle.write(text)
                handle.flush()
                os.fsync(handle.fileno())
            os.replace(temp, name, src_dir_fd=folder_fd, dst_dir_fd=folder_fd)
        except BaseException:
            os.unlink(temp, dir_fd=folder_fd)
            raise
        os.fsync(folder_fd)
    finally:
        os.close(folder_fd)


def set_aside(path: Path, label: str) -> Path:
    """Rename `path` to `<name>.<label>-<UTC time>[-n]` in its folder, replacing nothing: the
    file is kept, out of the way. Returns the new path."""
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    for attempt in range(100):
        suffix = f"-{attempt}" if attempt else ""
        aside = path.with_name(f"{path.name}.{label}-{stamp}{suffix}")
        if not os.path.lexists(aside):
            os.rename(path, aside)
            fsync_folder(path.parent)
            return aside
    raise FileExistsError(errno.EEXIST, "no free name to set the file aside", str(path))


def fsync_folder(folder: Path) -> None:
    fd = os.open(folder, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)
