"""The magnetic measurement: pulse demodulation (magnetometer samples -> field of each coil at the
sensor), the 6-DOF solution (3x3 field matrix -> position and orientation relative to the source, with
covariance), its turn into the global frame (paper Eq. 7), and the coil calibration on a known grid.

Pure and deterministic: no I/O in the pipeline path, no clock, no randomness.
"""

from tracker.magnetic.demodulation import PulseDemodulator, PulseField, PulseFlags, demodulate_cycle
from tracker.magnetic.options import MagneticOptions
from tracker.magnetic.solver import MagneticFix, MagneticFlags, fix_to_global, solve_fields, solve_matrix

__all__ = [
    "MagneticFix",
    "MagneticFlags",
    "MagneticOptions",
    "PulseDemodulator",
    "PulseField",
    "PulseFlags",
    "demodulate_cycle",
    "fix_to_global",
    "solve_fields",
    "solve_matrix",
]
