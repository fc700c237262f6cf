"""facescan: a coded-light 3D face scanner and an expression-invariant face recognizer.

The distribution's own package holds only what every subsystem shares: the
settings (`facescan.settings`), the error type users see (`facescan.errors`)
and the command line (`facescan.station.cli`). The work itself lives in the top-level
packages `acquisition`, `calibration`, `recognition` and `sim`.
"""

import os as _os
import sys as _sys

__version__ = "0.1.0"

# The streaming pipeline runs stages in threads, and the numba kernels release the GIL, so two
# parallel kernels can run at once: only a thread-safe numba threading layer (TBB or OpenMP)
# allows that; the fallback 'workqueue' layer would abort the process. A user's setting wins.
_os.environ.setdefault("NUMBA_THREADING_LAYER", "threadsafe")
if "numba" in _sys.modules:
    _sys.modules["numba"].config.THREADING_LAYER = _os.environ["NUMBA_THREADING_LAYER"]
