"""Writing a file so that readers see the old one or the new one whole, never a part."""
from __future__ import annotations

import contextlib
import os
import tempfile
from pathlib import Path
from typing import IO, Iterator

_SUFFIX = ".tmp"   # a temporary of ``path`` is named <path.name>.<random><_SUFFIX>


def remove_stale_temporaries(path) -> None:
    """Remove the temporaries of ``path`` that an atomic_write killed mid-write left behind. Only for
    a file with a single writer (a checkpoint): another writer's temporary would go too."""
    path = Path(path)
    if path.parent.is_dir():
        for stale in path.parent.glob(path.name + ".*" + _SUFFIX):
            stale.unlink(missing_ok=True)


@contextlib.contextmanager
def atomic_write(path, mode: str = "wb", fsync: bool = False) -> Iterator[IO]:
    """Yield a file open for writing (``mode`` "w" or "wb") whose content replaces ``path`` when
    the block ends normally; on any exception (Ctrl-C included) it is removed and ``path`` keeps
    what it had. The temporary file lies beside ``path`` (so os.replace is a rename on one file
    system) under a unique name (so concurrent writers never mix their bytes). fsync: flush it to
    disk before the rename, for files a crash must not leave empty (checkpoints)."""
    if mode not in ("w", "wb"):
        raise ValueError(f"mode must be 'w' or 'wb', got {mode!r}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=path.name + ".", suffix=_SUFFIX, dir=path.parent)
    try:
        with os.fdopen(fd, mode) as fh:
            yield fh
            fh.flush()
            if fsync:
                os.fsync(fh.fileno())
        # mkstemp creates the file 0600; give it the mode an open() would have (0666 less the umask)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
