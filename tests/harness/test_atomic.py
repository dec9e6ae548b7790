"""rgm_scene.atomic.atomic_write: the new content whole on success; on an error (Ctrl-C too) the old
file untouched and no temporary left; the mode an open() would give."""
import os
import stat

import pytest

from rgm_scene.atomic import atomic_write


def test_success_replaces_the_file_with_normal_permissions(tmp_path):
    path = tmp_path / "sub" / "log.jsonl"
    with atomic_write(path, "w") as fh:
        fh.write("a\n")
        assert not path.exists(), "visible before the block ended"
    assert path.read_text() == "a\n"
    umask = os.umask(0)
    os.umask(umask)
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~umask
    with atomic_write(path, "wb", fsync=True) as fh:
        fh.write(b"b\n")
    assert path.read_bytes() == b"b\n" and sorted(os.listdir(path.parent)) == ["log.jsonl"]


@pytest.mark.parametrize("error", [RuntimeError, KeyboardInterrupt])
def test_an_error_keeps_the_old_file_and_leaves_no_temporary(tmp_path, error):
    path = tmp_path / "out.json"
    path.write_text("old")
    with pytest.raises(error):
        with atomic_write(path, "w") as fh:
            fh.write("half")
            raise error("stopped")
    assert path.read_text() == "old" and os.listdir(tmp_path) == ["out.json"]


def test_other_modes_are_refused(tmp_path):
    with pytest.raises(ValueError, match="mode must be 'w' or 'wb', got 'a'"):
        with atomic_write(tmp_path / "x", "a"):
            pass
    assert not (tmp_path / "x").exists()


def test_stale_temporaries_of_one_file_only_are_removed(tmp_path):
    from rgm_scene.atomic import remove_stale_temporaries

    for name in ("last.pt.k3j2.tmp", "last.pt", "best.pt.x1.tmp", "last.pt.bak"):
        (tmp_path / name).write_bytes(b"x")
    remove_stale_temporaries(tmp_path / "last.pt")
    assert sorted(os.listdir(tmp_path)) == ["best.pt.x1.tmp", "last.pt", "last.pt.bak"]
    remove_stale_temporaries(tmp_path / "none" / "last.pt")   # no folder yet: nothing to remove
    assert not (tmp_path / "none").exists()
