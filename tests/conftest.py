"""A test process and what it starts run BLAS and OpenMP on one thread: ``pytest -n
auto`` already runs a process a core, and thread pools of a core's size on top of
that oversubscribe it (a motion-model fit took 2.5 s in the suite, 0.07 s alone).
The thread counts change no result the tests hold."""
from __future__ import annotations

import os

for _var in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_var, "1")  # for the processes the tests start
from threadpoolctl import threadpool_limits  # noqa: E402

threadpool_limits(1)  # and for this one, whose numpy may be loaded already
