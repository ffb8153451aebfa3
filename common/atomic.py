"""Files on disk: written so a crash never leaves a half-written one, read with clear errors."""
from __future__ import annotations

import contextlib
import hashlib
import io
import os
import secrets
import socket
import time
import tomllib
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from .errors import FormatError


TEMP_MARK = ".tmp-"
# a temporary of another host (a shared file system) older than this whose
# writer cannot be asked is left from a crash; one of this host whose writer
# is gone is removed at once
STALE_S = 3600.0
# the writer's host in a temporary's name: 8 hex digits of its name's hash
HOST_TAG = hashlib.blake2s(socket.gethostname().encode(), digest_size=4).hexdigest()


def temp_name(target: Path) -> Path:
    """``.NAME.tmp-PID-RANDOM-HOST.SUFFIX`` beside ``target``: hidden, the
    writer's pid and host (so that a later run can tell a crashed writer's
    leftovers), and ``target``'s suffix, because some writers (OpenCV's video
    writer) pick the format from it."""
    return target.with_name(f".{target.name}{TEMP_MARK}{os.getpid()}-{secrets.token_hex(4)}-{HOST_TAG}"
                            f"{target.suffix}")


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # someone else's process
        return True
    return True


def clean_stale(target: str | os.PathLike[str], older_than_s: float = STALE_S) -> list[Path]:
    """Remove the temporaries of ``target`` that a crashed writer left: named
    after a process of this host that no longer runs, or, of another host (or
    named without one), older than ``older_than_s`` and not of a process
    running here.  Returns what was removed."""
    target = Path(target)
    prefix = f".{target.name}{TEMP_MARK}"
    removed = []
    now = time.time()
    try:
        entries = list(target.parent.iterdir())
    except OSError:
        return removed
    for p in entries:
        if not p.name.startswith(prefix):
            continue
        parts = p.name[len(prefix):].split("-")
        pid = parts[0]
        here = len(parts) >= 3 and parts[2][:len(HOST_TAG)] == HOST_TAG
        try:
            if not pid.isdigit() or _alive(int(pid)) or (not here and now - p.lstat().st_mtime < older_than_s):
                continue
            p.unlink()
            removed.append(p)
        except OSError:
            continue
    return removed


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str], mode: int = 0o666) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success move it over ``path``.

    The temporary is created empty with ``mode`` (less the umask, as ``open``
    does: the usual 0644 for 0666 under umask 022), before the caller writes
    it, so a secret made with ``mode=0o600`` is never readable by others.
    Writers that reopen the path keep its mode.  On error the temporary is
    removed and ``path`` is untouched.
    """
    target = Path(path)
    clean_stale(target)
    tmp = temp_name(target)
    os.close(os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL, mode))
    try:
        yield tmp
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def atomic_write_bytes(path: str | os.PathLike[str], data: bytes, mode: int = 0o666) -> None:
    """Write ``data`` to ``path`` so that readers see the old file or the new one
    (``mode``: as for ``atomic_path``)."""
    with atomic_path(path, mode) as tmp:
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
    except UnicodeDecodeError:
        from common.file_kinds import describe_bytes

        with open(p, "rb") as f:
            what = describe_bytes(f.read(16))
        raise FormatError(p, None, f"not a TOML file: {what or 'not UTF-8 text'}") from None
    except OSError as e:
        raise FormatError(p, None, f"unreadable: {e}") from None
