"""Supply pressure waveforms (gauge MPa against time in s) split into smooth pieces.

Units: MPa (gauge; 1 mbar = 1e-4 MPa), s, Hz.

Shapes (phase phi = frac(f t), amplitude A, offset p0; every waveform starts at t = 0):

* ``ramp``: the waveform generator's ramp, rising linearly from p0 - A to p0 + A over the
  fraction ``symmetry`` of the period, then falling linearly back over the rest. ``symmetry``
  = 1 is the sawtooth (instantaneous drop from p0 + A to p0 - A at the end of every period, the
  default), 0.5 the triangle.
* ``square``: p0 + A for phi < 1/2, p0 - A after.
* ``sine``: p0 + A sin(2 pi f t).
* ``step``: p0 + A for t > 0 (the frequency only sets the duration cycles / f).

:func:`pieces` returns the waveform as a list of intervals on which it is smooth (linear,
constant or sinusoidal), so that the integrator never steps across a jump or a kink.
"""

from __future__ import annotations

import math
from collections.abc import Callable

from workbench.network.settings import Drive

Piece = tuple[float, float, Callable[[float], float]]


def _linear(t0: float, p0: float, slope: float) -> Callable[[float], float]:
    return lambda t: p0 + slope * (t - t0)


def _const(p: float) -> Callable[[float], float]:
    return lambda t: p


def pieces(drive: Drive, frequency: float, t_end: float) -> list[Piece]:
    """The waveform on [0, t_end] as smooth pieces ``(t_start, t_stop, p(t))``."""
    a, p0, f = drive.amplitude, drive.offset, frequency
    period = 1.0 / f
    n_cycles = math.ceil(t_end * f - 1e-12)
    out: list[Piece] = []
    if drive.waveform == "step":
        return [(0.0, t_end, _const(p0 + a))]
    if drive.waveform == "sine":
        w = 2 * math.pi * f
        fun = lambda t: p0 + a * math.sin(w * t)  # noqa: E731
        return [(c * period, min((c + 1) * period, t_end), fun) for c in range(n_cycles)]
    for c in range(n_cycles):
        tc = c * period
        if drive.waveform == "square":
            cuts = [
                (tc, tc + 0.5 * period, _const(p0 + a)),
                (tc + 0.5 * period, tc + period, _const(p0 - a)),
            ]
        else:  # ramp
            s = drive.symmetry
            t_up = tc + s * period
            cuts = [(tc, t_up, _linear(tc, p0 - a, 2 * a / (s * period)))]
            if s < 1.0:
                cuts.append((t_up, tc + period, _linear(t_up, p0 + a, -2 * a / ((1 - s) * period))))
        for ta, tb, fun in cuts:
            if ta < t_end - 1e-15:
                out.append((ta, min(tb, t_end), fun))
    return out


def waveform(drive: Drive, frequency: float, t):
    """Evaluate the waveform at times ``t`` (array), right-continuous at jumps."""
    import numpy as np

    t = np.atleast_1d(np.asarray(t, dtype=float))
    a, p0, f = drive.amplitude, drive.offset, frequency
    phi = np.mod(t * f, 1.0)
    if drive.waveform == "step":
        return np.full_like(t, p0 + a)
    if drive.waveform == "sine":
        return p0 + a * np.sin(2 * np.pi * f * t)
    if drive.waveform == "square":
        return np.where(phi < 0.5, p0 + a, p0 - a)
    s = drive.symmetry
    up = p0 - a + 2 * a * phi / s
    if s >= 1.0:
        return up
    return np.where(phi < s, up, p0 + a - 2 * a * (phi - s) / (1 - s))
