"""Warp's console output: quiet unless asked for.

Warp prints a banner when it initialises and a line for every module it
loads; the ``phalanx`` commands call :func:`configure_warp` before anything
initialises Warp, so that only ``phalanx -v`` shows them.  Warp reads
``warp.config.log_level`` when it initialises and at every module load.
"""
from __future__ import annotations

import os
import sys
import tempfile

_verbose = False

# printed by Warp's native library on every start of a machine without a GPU driver
NO_DRIVER = "Could not find or load the NVIDIA CUDA driver"


def configure_warp(verbose: bool = False) -> None:
    """Show Warp's banner and module loads when ``verbose``, else only its warnings.

    Quiet, it also initialises Warp at once with the native library's stderr
    caught, so that a machine without a GPU driver does not say so on every
    command (``phalanx -v`` does; any other native line is passed on).
    """
    global _verbose
    _verbose = bool(verbose)
    import warp as wp

    wp.config.log_level = wp.LOG_INFO if verbose else wp.LOG_WARNING
    if not verbose:
        _init_without_driver_notice(wp)


def warp_verbose() -> bool:
    """What the last :func:`configure_warp` chose (local workers inherit it)."""
    return _verbose


def _init_without_driver_notice(wp) -> None:
    try:
        fd = sys.stderr.fileno()
    except (AttributeError, ValueError, OSError):  # stderr replaced (a test runner): nothing to filter
        wp.init()
        return
    sys.stderr.flush()
    saved = os.dup(fd)
    with tempfile.TemporaryFile(mode="w+b") as caught:
        os.dup2(caught.fileno(), fd)
        try:
            wp.init()
        finally:
            os.dup2(saved, fd)
            os.close(saved)
            caught.seek(0)
            text = caught.read().decode(errors="replace")
    rest = "".join(line for line in text.splitlines(keepends=True) if NO_DRIVER not in line)
    if rest:
        sys.stderr.write(rest)
        sys.stderr.flush()
