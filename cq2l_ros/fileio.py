"""Small file helpers: atomic writes (a reader sees the old file or the new one, never half)."""

from __future__ import annotations

import os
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
