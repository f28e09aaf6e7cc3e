"""Local-solver agents: parametric pieces (numerics) and bus wiring."""

import os as _os

# Agents factor many small dense matrices; BLAS threads only add spin-wait overhead there
# (measured: 20 ms instead of 0.2 ms per piece on a busy 2-core machine), and parallelism
# comes from agent processes. Must be set before numpy loads OpenBLAS; users may override.
for _var in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    _os.environ.setdefault(_var, "1")
