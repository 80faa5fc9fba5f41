"""Frequency-response estimation from plain time series (Figure 7 of Schwarz, Heckmann,
Keck, Modelica Conference 2015).

The estimator takes sampled signals only, so the same code serves a simulation and a
log recorded on the rig (`rig frf --log`). Spectral densities by Welch's method
(scipy.signal.csd / welch, Hann window, 50 % overlap).

- Open loop, input u and output y: H1 = S_uy / S_uu, coherence |S_uy|^2/(S_uu S_yy).
- Closed loop (the rig is unstable without its controller, so the chirp is added to
  the controller's torque): with the excitation r known, the plant estimate
  H = S_ry / S_ru (the joint input-output method) is unbiased by the feedback; the
  coherence of r with y is reported.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from scipy import signal

Array = NDArray[np.float64]


@dataclass(frozen=True)
class Frf:
    """An estimated frequency response: f [Hz], H (complex, output unit per input unit),
    coherence [0..1]."""

    f: Array
    H: NDArray[np.complex128]
    coherence: Array

    @property
    def magnitude_db(self) -> Array:
        """20 log10 |H| [dB]."""
        out: Array = 20.0 * np.log10(np.abs(self.H))
        return out

    @property
    def phase_deg(self) -> Array:
        """The phase of H, unwrapped over f [deg]."""
        out: Array = np.degrees(np.unwrap(np.angle(self.H)))
        return out


def estimate_frf(u: Array, y: Array, fs: float, *, r: Array | None = None,
                 nperseg: int = 4096) -> Frf:
    """Estimate the response from u to y sampled at fs [Hz] (see the module docstring).

    If the excitation r is given, H = S_ry / S_ru (closed loop); else H = S_uy / S_uu.
    nperseg: Welch segment length [samples]; the frequency resolution is fs / nperseg.
    """
    u = np.asarray(u, dtype=float)
    y = np.asarray(y, dtype=float)
    if u.shape != y.shape or u.ndim != 1:
        raise ValueError("u and y must be 1-D arrays of equal length")
    n = min(nperseg, u.size)
    if r is None:
        f, Suy = signal.csd(u, y, fs=fs, nperseg=n)
        _, Suu = signal.welch(u, fs=fs, nperseg=n)
        _, coh = signal.coherence(u, y, fs=fs, nperseg=n)
        H = Suy / Suu
    else:
        r = np.asarray(r, dtype=float)
        f, Sry = signal.csd(r, y, fs=fs, nperseg=n)
        _, Sru = signal.csd(r, u, fs=fs, nperseg=n)
        _, coh = signal.coherence(r, y, fs=fs, nperseg=n)
        H = Sry / Sru
    return Frf(f=f, H=H.astype(np.complex128), coherence=coh)


def chirp(t: Array, f0: float, f1: float, amplitude: float) -> Array:
    """A logarithmic chirp from f0 to f1 [Hz] over the span of t [s], amplitude in the
    input's unit."""
    out: Array = amplitude * signal.chirp(t, f0=f0, t1=float(t[-1]), f1=f1, method="logarithmic")
    return out


def model_frf(A: Array, B: Array, out_row: int, in_col: int, f: Array) -> NDArray[np.complex128]:
    """The transfer function C (j w I - A)^-1 B of one input/output pair at f [Hz]."""
    n = A.shape[0]
    H = np.empty(f.size, dtype=np.complex128)
    eye = np.eye(n)
    for i, fi in enumerate(f):
        H[i] = np.linalg.solve(2j * np.pi * fi * eye - A, B[:, in_col])[out_row]
    return H
