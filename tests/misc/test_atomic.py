import os
import stat

import pytest

from copper_probe._atomic import atomic_path, atomic_write_text


def test_atomic_write_replaces_whole_file_with_default_permissions(tmp_path):
    target = tmp_path / "sub" / "out.txt"
    atomic_write_text(target, "one")
    atomic_write_text(target, "two")
    assert target.read_text() == "two"
    mask = os.umask(0)
    os.umask(mask)
    assert stat.S_IMODE(target.stat().st_mode) == 0o666 & ~mask
    assert [p.name for p in target.parent.iterdir()] == ["out.txt"]


def test_failed_write_leaves_the_old_file_and_no_temporary(tmp_path):
    target = tmp_path / "out.txt"
    target.write_text("old")
    with pytest.raises(RuntimeError, match="boom"):
        with atomic_path(target) as tmp:
            tmp.write_text("half")
            raise RuntimeError("boom")
    assert target.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["out.txt"]


def test_place_failures_are_recognised_in_each_writers_words(tmp_path, monkeypatch):
    """OSError errnos, other libraries' full-disk text, and torch's bare error on a folder with no space left."""
    import errno

    from copper_probe import _atomic
    from copper_probe._atomic import place_failure
    from copper_probe.errors import UserInputError

    assert place_failure(OSError(errno.EROFS, "Read-only file system")) == "Read-only file system"
    assert place_failure(RuntimeError("Error while serializing: I/O error: No space left on device (os error 28)")) \
        == "No space left on device"
    unexpected = RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos 62400 vs 62288")
    assert place_failure(unexpected) is None  # no folder to look at: a bug, not the place
    assert place_failure(unexpected, tmp_path) is None  # plenty of space here
    monkeypatch.setattr(_atomic, "_free_bytes", lambda folder: 512)
    assert place_failure(unexpected, tmp_path) == "No space left on device (512 bytes free)"
    assert place_failure(KeyError("x"), tmp_path) is None  # only OSError / RuntimeError are put down to the place
    assert place_failure(UserInputError("No space left"), tmp_path) is None
    assert place_failure(KeyboardInterrupt(), tmp_path) is None
