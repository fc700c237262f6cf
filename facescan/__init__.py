"""facescan: a coded-light 3D face scanner and an expression-invariant face recognizer.

The distribution's own package holds only what every subsystem shares: the
settings (`facescan.settings`), the error type users see (`facescan.errors`)
and the command line (`facescan.cli`). The work itself lives in the top-level
packages `acquisition`, `calibration`, `recognition` and `sim`.
"""

__version__ = "0.1.0"
