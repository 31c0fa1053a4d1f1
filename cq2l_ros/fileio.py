"""Small file helpers: atomic writes (a reader sees the old file or the new one, never half), and
bounded reads of the files a user gives (regular files only, at most N bytes, UTF-8).
"""

from __future__ import annotations

import os
import stat
from pathlib import Path


def _temporary_prefix(path: Path) -> str:
    return f".{path.name}."


def write_atomic(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` to ``path`` atomically: a temporary file in the same folder, fsync, rename.

    The temporary file is created with mode 0666, which the kernel masks with the process
    umask (as for any new file), so the umask is never read or changed (``os.umask`` is
    process-wide and racy with other threads). Its name carries the writer's pid, so
    ``remove_stale_temporaries`` can tell a killed writer's leftovers from a live one's.
    On any error the temporary file is removed and ``path`` is untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f"{_temporary_prefix(path)}{os.getpid()}.{os.urandom(4).hex()}.tmp"
    fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | getattr(os, "O_CLOEXEC", 0), 0o666)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as handle:
            handle.write(text)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)
    return path


def remove_stale_temporaries(path: str | os.PathLike) -> int:
    """Remove the temporary files that ``write_atomic(path, ...)`` left behind when its process
    was killed; return how many. A temporary file of a live process other than this one is kept.
    """
    path = Path(path)
    removed = 0
    if not path.parent.is_dir():
        return 0
    for tmp in path.parent.glob(f"{_temporary_prefix(path)}*.tmp"):
        pid_text = tmp.name[len(_temporary_prefix(path)):].split(".", 1)[0]
        if pid_text.isdigit() and int(pid_text) != os.getpid() and _alive(int(pid_text)):
            continue
        try:
            tmp.unlink()
            removed += 1
        except FileNotFoundError:
            pass
    return removed


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # exists, owned by someone else
        return True
    return True


# ---- bounded reads of the files a user gives ------------------------------------------------

#: The largest settings file read (YAML or JSON): task, robot mapping, noise and config files
#: are a few KB; 1 MiB leaves room and parses in well under a second.
MAX_SETTINGS_BYTES = 1 << 20
#: Longest part of a message that comes from the input (a value, a tag, a parser's complaint).
MAX_QUOTED_CHARS = 160


class InputFileError(ValueError):
    """A file that cannot be read as input: missing, not a regular file, too large, not UTF-8
    text, or (``cq2l_ros.yamlio``) not acceptable YAML. The message is one line and quotes at
    most ``MAX_QUOTED_CHARS`` characters of the input.
    """


def shorten(text: str, limit: int = MAX_QUOTED_CHARS) -> str:
    """``text`` on one line, cut to ``limit`` characters (``...`` marks a cut)."""
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def _kind(mode: int) -> str:
    kinds = ((stat.S_ISDIR, "a directory"), (stat.S_ISFIFO, "a FIFO"), (stat.S_ISCHR, "a character device"),
             (stat.S_ISBLK, "a block device"), (stat.S_ISSOCK, "a socket"))
    return next((name for test, name in kinds if test(mode)), "another kind of file")


def require_regular_file(path: str | os.PathLike, what: str = "the file") -> None:
    """``InputFileError`` (one line) unless ``path`` (a symlink followed) is a regular file:
    a FIFO blocks its reader, a device may never end, a directory is no file.
    """
    name = os.fspath(path)
    try:
        mode = os.stat(name).st_mode
    except OSError as err:
        raise InputFileError(f"{name}: cannot read: {err.strerror or err}") from None
    if not stat.S_ISREG(mode):
        link = "a symlink to " if os.path.islink(name) else ""
        raise InputFileError(f"{name}: not a regular file ({link}{_kind(mode)}); {what} must be a regular file")


def read_bytes_bounded(path: str | os.PathLike, max_bytes: int, what: str = "the file") -> bytes:
    """The bytes of the regular file ``path`` (a symlink is followed), at most ``max_bytes``.

    ``InputFileError`` (one line) if it cannot be opened, is not a regular file (a directory,
    FIFO, device or socket: their ``stat`` sizes say nothing, and reading one may block or
    never end) or holds more than ``max_bytes`` bytes. ``what`` names the file's kind in the
    message (``"a task file"``). The file is opened non-blocking, so a FIFO swapped in after the
    type check cannot block, and its type is checked again on the open descriptor.
    """
    name = os.fspath(path)
    require_regular_file(name, what)  # before opening: opening a device can have effects
    try:
        fd = os.open(name, os.O_RDONLY | os.O_NONBLOCK | getattr(os, "O_NOCTTY", 0) | getattr(os, "O_CLOEXEC", 0))
    except OSError as err:
        raise InputFileError(f"{name}: cannot read: {err.strerror or err}") from None
    try:
        info = os.fstat(fd)
        if not stat.S_ISREG(info.st_mode):
            raise InputFileError(f"{name}: not a regular file ({_kind(info.st_mode)}); {what} must be a regular file")
        if info.st_size > max_bytes:
            raise InputFileError(f"{name}: larger than {max_bytes} bytes, the limit for {what}")
        chunks, total = [], 0
        while total <= max_bytes:  # read one byte past the limit: a file that grew is refused too
            chunk = os.read(fd, min(max_bytes + 1 - total, 1 << 20))
            if not chunk:
                break
            chunks.append(chunk)
            total += len(chunk)
    except OSError as err:
        raise InputFileError(f"{name}: cannot read: {err.strerror or err}") from None
    finally:
        os.close(fd)
    if total > max_bytes:
        raise InputFileError(f"{name}: larger than {max_bytes} bytes, the limit for {what}")
    return b"".join(chunks)


def read_text_bounded(path: str | os.PathLike, max_bytes: int, what: str = "the file") -> str:
    """The UTF-8 text of the regular file ``path``, at most ``max_bytes`` bytes
    (:func:`read_bytes_bounded`); ``InputFileError`` also if it is not UTF-8.
    """
    data = read_bytes_bounded(path, max_bytes, what)
    try:
        return data.decode("utf-8")
    except UnicodeDecodeError as err:
        raise InputFileError(f"{os.fspath(path)}: not UTF-8 text (byte 0x{data[err.start]:02x} at offset "
                             f"{err.start}); {what} must be UTF-8 text") from None


def same_file(a: str | os.PathLike, b: str | os.PathLike) -> bool:
    """Whether ``a`` and ``b`` name one file: equal after resolving symlinks and ``..``, or,
    when both exist, one inode (a hard link).
    """
    a, b = Path(a), Path(b)
    if a.resolve() == b.resolve():
        return True
    try:
        return os.path.samefile(a, b)
    except OSError:  # one of them does not exist (yet)
        return False


def overwritten_input(outputs: list[Path], inputs: list[str | os.PathLike]) -> tuple[Path, Path] | None:
    """The first ``(output, input)`` pair where writing ``output`` would replace ``input``, else ``None``."""
    for output in outputs:
        for source in inputs:
            if same_file(output, source):
                return output, Path(source)
    return None


def remove_stale_temporaries_in(folder: str | os.PathLike) -> int:
    """``remove_stale_temporaries`` for every file of ``folder``: the temporaries that killed
    ``write_atomic`` calls left there, whatever file they were for; how many were removed.
    """
    folder = Path(folder)
    if not folder.is_dir():
        return 0
    targets = set()
    for tmp in folder.glob(".*.tmp"):
        stem = tmp.name[1:-len(".tmp")]
        parts = stem.rsplit(".", 2)  # <target>.<pid>.<random>, or <target>.<random> (no pid)
        targets.add(parts[0] if len(parts) == 3 and parts[1].isdigit() else stem.rsplit(".", 1)[0])
    return sum(remove_stale_temporaries(folder / target) for target in sorted(targets))
