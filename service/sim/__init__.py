"""PyBullet world: kinematics, collision, virtual execution, reward and the contract's checker."""
from __future__ import annotations

import contextlib
import ctypes
import os
import sys


@contextlib.contextmanager
def quiet_native_output():
    """Silence what native code writes to fds 1 and 2 inside the block.

    PyBullet prints its build time on import and "argv[0]=" on connect from C; on a pipe that would
    corrupt machine-readable output such as `pickbrain check --json`.
    """
    libc = ctypes.CDLL(None)
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(1), os.dup(2)]
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
        yield
    finally:
        libc.fflush(None)  # C stdio buffers must drain into /dev/null, not into the restored fds
        os.dup2(saved[0], 1)
        os.dup2(saved[1], 2)
        for fd in (*saved, devnull):
            os.close(fd)


with quiet_native_output():
    import pybullet  # noqa: E402,F401  (imported here, quietly, before any submodule does)
