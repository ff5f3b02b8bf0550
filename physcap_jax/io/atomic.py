"""Atomic file writing: no half-written outputs (docs/formats.md, "Conventions").

Writers produce a temporary file in the destination directory and rename it
over the destination only after the content is complete; ``os.replace`` is
atomic within one file system, so readers see either the old file, or the new
one, never a partial one. On any exception the temporary file is removed.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import IO

__all__ = ["atomic_open", "atomic_path", "atomic_write_bytes", "atomic_write_text"]


def _umask() -> int:
    # os.umask can only be read by setting it; do it once, at import, before any threads
    # are likely to be writing files.
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


_FILE_MODE = 0o666 & ~_umask()


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike) -> Iterator[Path]:
    """Yields a temporary path next to ``path``; renames it to ``path`` on success.

    Parent directories are created. The temporary name keeps the destination's
    extension (``.out.mp4`` -> ``.out.mp4.tmpXXXX.mp4``) because some writers
    (cv2.VideoWriter, np.savez) choose the format by, or append, an extension.
    The file exists (empty) when yielded; the caller may overwrite it.

    Args:
        path: Final destination.

    Yields:
        The temporary path to write to.

    Raises:
        Whatever the body raises; the temporary file is deleted first and the
        destination is left untouched.
    """
    dest = Path(path)
    dest.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(dir=dest.parent, prefix=f".{dest.name}.tmp",
                                    suffix=dest.suffix)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        # mkstemp creates mode 0600; give the result the permissions a plain open() would.
        os.chmod(tmp, _FILE_MODE)
        os.replace(tmp, dest)
    except BaseException:
        # BaseException: a Ctrl-C during a long render must not leave the temp file either.
        with contextlib.suppress(OSError):
            tmp.unlink()
        raise


@contextlib.contextmanager
def atomic_open(path: str | os.PathLike, mode: str = "w", encoding: str | None = None
                ) -> Iterator[IO]:
    """Opens a temporary file for writing; it becomes ``path`` when the block ends.

    Args:
        path: Final destination.
        mode: "w" (text) or "wb" (binary).
        encoding: Text encoding (default UTF-8 for text mode).

    Yields:
        The open file object.
    """
    if mode not in ("w", "wb"):
        raise ValueError(f"atomic_open: mode must be 'w' or 'wb', got {mode!r}")
    if "b" not in mode and encoding is None:
        encoding = "utf-8"
    with atomic_path(path) as tmp:
        with open(tmp, mode, encoding=encoding) as f:
            yield f
            f.flush()
            # fsync so that a crash right after the rename cannot leave an empty file.
            os.fsync(f.fileno())


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Writes ``data`` to ``path`` atomically (creating parent directories).

    Returns:
        ``path`` as a Path.
    """
    with atomic_open(path, "wb") as f:
        f.write(data)
    return Path(path)


def atomic_write_text(path: str | os.PathLike, text: str, encoding: str = "utf-8") -> Path:
    """Writes ``text`` to ``path`` atomically (creating parent directories).

    Returns:
        ``path`` as a Path.
    """
    with atomic_open(path, "w", encoding=encoding) as f:
        f.write(text)
    return Path(path)
