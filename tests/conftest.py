"""Session hooks: the sm_90 compiles of ``test_cuda_compile.py`` start as soon as
the run's tests are known, each in a process of its own, so that they run on a
core the tests leave idle (the suite itself runs on one) instead of in turn.

A test process and what it starts run BLAS and OpenMP on one thread: ``pytest -n
auto`` already runs a process a core, and thread pools of a core's size on top of
that oversubscribe it (a motion-model fit took 2.5 s in the suite, 0.07 s alone).
The thread counts change no result the tests hold."""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # for the processes the tests start
from threadpoolctl import threadpool_limits  # noqa: E402

threadpool_limits(1)  # and for this one, whose numpy may be loaded already

ROOT = Path(__file__).resolve().parents[1]
# target -> (process, the file its stderr goes to), started by pytest_collection_finish
SM90_COMPILES: dict = {}


def start_sm90_compile(target: str):
    """``deploy/gpu/cubin_sizes.py TARGET --json`` (a layout or a module, then
    any options: "sweep-raster-sil --forearm") in the background (stderr to a
    file: a pipe nobody reads could fill and stall it)."""
    if target not in SM90_COMPILES:
        err = tempfile.TemporaryFile(mode="w+")
        proc = subprocess.Popen([sys.executable, str(ROOT / "deploy" / "gpu" / "cubin_sizes.py"), *target.split(),
                                 "--json"], cwd=ROOT, stdout=subprocess.PIPE, stderr=err, text=True)
        SM90_COMPILES[target] = (proc, err)
    return SM90_COMPILES[target]


def pytest_collection_finish(session) -> None:
    for item in session.items:
        callspec = getattr(item, "callspec", None)
        if item.name.startswith("test_worker_kernels_compile_for_sm90") and callspec is not None:
            if not any(mark.name == "skipif" and mark.args and mark.args[0] for mark in item.iter_markers()):
                start_sm90_compile(callspec.params["target"])


def pytest_sessionfinish(session, exitstatus) -> None:
    for proc, err in SM90_COMPILES.values():
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        err.close()
