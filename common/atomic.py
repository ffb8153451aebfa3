"""Files on disk: written so a crash never leaves a half-written one, read with clear errors."""
from __future__ import annotations

import contextlib
import io
import os
import tempfile
import tomllib
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .errors import FormatError


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success move it over ``path``.

    The temporary keeps ``path``'s suffix because some writers (OpenCV's video
    writer) pick the container from it.  On error the temporary is removed and
    ``path`` is untouched.
    """
    target = Path(path)
    fd, tmp_name = tempfile.mkstemp(
        dir=target.parent, prefix=f".{target.stem}.", suffix=f".tmp{target.suffix}"
    )
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        yield tmp
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes) -> None:
    """Write ``data`` to ``path`` so that readers see the old file or the new one."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            # without fsync a power cut after the rename can leave an empty file
            os.fsync(f.fileno())


def npz_bytes(arrays: Mapping[str, np.ndarray]) -> bytes:
    """An uncompressed ``.npz`` archive of ``arrays`` as bytes."""
    buf = io.BytesIO()
    np.savez(buf, **arrays)
    return buf.getvalue()


def read_toml(path: str | os.PathLike[str], missing: str = "file not found") -> dict[str, Any]:
    """Parse a TOML file; every failure is a FormatError naming the file."""
    p = Path(path)
    try:
        with open(p, "rb") as f:
            return tomllib.load(f)
    except FileNotFoundError:
        raise FormatError(p, None, missing) from None
    except tomllib.TOMLDecodeError as e:
        raise FormatError(p, None, f"invalid TOML: {e}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise FormatError(p, None, f"unreadable: {e}") from None
