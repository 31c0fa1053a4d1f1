"""Atomic writes: permissions from the umask without touching it, cleanup of killed writers."""

from __future__ import annotations

import os
import subprocess
import sys
import threading

import pytest

from cq2l_ros.fileio import remove_stale_temporaries, write_atomic


def test_write_atomic_never_reads_or_changes_the_umask(tmp_path, monkeypatch):
    umask = os.umask(0o027)  # a distinctive umask, restored below
    try:
        def forbidden(_mask):
            raise AssertionError("os.umask is process-wide: another thread's files would get this mask")

        monkeypatch.setattr(os, "umask", forbidden)
        seen = []
        stop = threading.Event()

        def other_thread():  # creates files while the writer runs: they must get the real umask
            i = 0
            while not stop.is_set():
                p = tmp_path / f"other{i}"
                fd = os.open(p, os.O_CREAT | os.O_WRONLY, 0o666)
                os.close(fd)
                seen.append(os.stat(p).st_mode & 0o777)
                i += 1

        thread = threading.Thread(target=other_thread)
        thread.start()
        try:
            for i in range(50):
                path = write_atomic(tmp_path / "sub" / "file.json", f"{i}\n")
        finally:
            stop.set()
            thread.join()
        assert path.read_text() == "49\n"
        assert os.stat(path).st_mode & 0o777 == 0o640
        assert seen and set(seen) == {0o640}
        assert [p.name for p in path.parent.iterdir()] == ["file.json"]  # no temporary file left
    finally:
        monkeypatch.undo()
        os.umask(umask)


def test_a_failed_write_keeps_the_old_file_and_leaves_no_temporary(tmp_path, monkeypatch):
    path = write_atomic(tmp_path / "c.json", "old")

    def no_space(_fd):
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", no_space)
    with pytest.raises(OSError, match="No space"):
        write_atomic(path, "new")
    assert path.read_text() == "old" and sorted(p.name for p in tmp_path.iterdir()) == ["c.json"]


def test_stale_temporaries_of_killed_writers_are_removed(tmp_path):
    target = tmp_path / "checkpoint.json"
    target.write_text("good")
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead_pid = int(dead.stdout)
    old_style = tmp_path / ".checkpoint.json.k3j2h1ab.tmp"  # mkstemp's names, before the pid was in them
    killed = tmp_path / f".checkpoint.json.{dead_pid}.00ff00ff.tmp"
    live = tmp_path / f".checkpoint.json.{os.getppid()}.00ff00ff.tmp"  # a writer that is still running
    other = tmp_path / ".curve.csv.123.tmp"
    for p in (old_style, killed, live, other):
        p.write_text("partial")
    assert remove_stale_temporaries(target) == 2
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["checkpoint.json", live.name, other.name])
    assert remove_stale_temporaries(tmp_path / "missing" / "checkpoint.json") == 0


def test_the_stale_temporaries_of_every_file_of_a_folder_are_removed(tmp_path):
    from cq2l_ros.fileio import remove_stale_temporaries_in

    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    dead = int(gone.stdout)
    stale = [tmp_path / f".checkpoint.json.{dead}.0badc0de.tmp", tmp_path / f".curve.csv.{dead}.12345678.tmp",
             tmp_path / ".selected.json.k3j2h1ab.tmp"]  # a writer's pid, or none in the name
    for path in stale:
        path.write_text("half")
    live = tmp_path / f".result.json.{os.getppid()}.abcdef01.tmp"  # a live writer's (the test's parent)
    live.write_text("busy")
    (tmp_path / "keep.tmp").write_text("not a temporary of write_atomic")
    assert remove_stale_temporaries_in(tmp_path) == 3
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([live.name, "keep.tmp"])
