"""Where a benchmark ran: CPU model, devices, versions, date and load."""
from __future__ import annotations

import datetime
import os
import platform
from pathlib import Path


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo (platform's guess elsewhere)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def environment(devices: list[str]) -> dict:
    import cv2
    import numpy as np
    import warp as wp

    names = {}
    for d in devices:
        try:
            names[d] = wp.get_device(d).name
        except (RuntimeError, ValueError) as e:
            names[d] = f"unavailable: {e}"
    return {
        "date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"),
        "host": platform.node(),
        "cpu_model": cpu_model(),
        "cpu_count": os.cpu_count(),
        # other jobs on the machine show here; wall-clock rates suffer, CPU-time rates less
        "load_average": list(os.getloadavg()) if hasattr(os, "getloadavg") else None,
        "python": platform.python_version(),
        "warp_version": wp.__version__,
        "numpy_version": np.__version__,
        "opencv_version": cv2.__version__,
        "cuda_devices": int(wp.get_cuda_device_count()),
        "devices": names,
    }
