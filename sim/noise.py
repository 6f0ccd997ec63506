"""Procedural noise for the synthetic world: periodic fractal tables (looked up by sim.kernels).

* :func:`surface_table` is a periodic 2D table of fractal noise with its analytic gradient, built
  once per process by FFT (a pure function of its arguments: ``functools.lru_cache`` only saves
  the work). Channel 0 is the wall displacement field (roughness, unit standard deviation), 1 and
  2 its derivatives along the table's two axes (per cell), 3 an albedo field (unit std). Walls
  look it up at ``(s, u)`` (distance along the tunnel, distance around its perimeter).
* :func:`profile_table` is a periodic 1D fractal noise with its derivative: the cave radius along
  its axis (chambers and squeezes).
"""

from __future__ import annotations

import functools

import numpy as np

TABLE_SHAPE = (1024, 256)  # cells along s, cells around the perimeter
TABLE_SEED = 20210921  # fixed: every world shares the same table and offsets into it
PROFILE_LEN = 1024


def _fractal_2d(rng, shape, beta, k_lo, k_hi):
    """Unit-std periodic noise with power spectrum ~ k^-beta between k_lo and k_hi (cycles/cell),
    and its gradient (per cell)."""
    n0, n1 = shape
    k0 = np.fft.fftfreq(n0)[:, None]
    k1 = np.fft.rfftfreq(n1)[None, :]
    k = np.sqrt(k0 * k0 + k1 * k1)
    k[0, 0] = 1.0
    amp = k ** (-beta / 2.0)
    amp *= 1.0 - np.exp(-((k / k_lo) ** 2))  # high-pass: no features longer than ~1/k_lo cells
    amp *= np.exp(-((k / k_hi) ** 2))  # soft low-pass against aliasing
    amp[0, 0] = 0.0
    spec = (rng.standard_normal(amp.shape) + 1j * rng.standard_normal(amp.shape)) * amp
    f = np.fft.irfft2(spec, s=shape)
    g0 = np.fft.irfft2(spec * (2j * np.pi * k0), s=shape)
    g1 = np.fft.irfft2(spec * (2j * np.pi * k1), s=shape)
    sd = f.std()
    return f / sd, g0 / sd, g1 / sd


@functools.lru_cache(maxsize=2)
def surface_table(seed: int = TABLE_SEED) -> np.ndarray:
    """(1024, 256, 4) float32, read-only: displacement, d/ds, d/du (per cell), albedo noise."""
    rng = np.random.default_rng(seed)
    d, gs, gu = _fractal_2d(rng, TABLE_SHAPE, beta=3.2, k_lo=1 / 160.0, k_hi=0.35)
    alb, _, _ = _fractal_2d(rng, TABLE_SHAPE, beta=1.6, k_lo=1 / 60.0, k_hi=0.45)
    t = np.stack([d, gs, gu, alb], axis=-1).astype(np.float32)
    t.flags.writeable = False
    return t


@functools.lru_cache(maxsize=2)
def profile_table(seed: int = TABLE_SEED + 1) -> np.ndarray:
    """(1024, 2) float32, read-only: unit-std 1D noise with wavelengths of ~8..100 cells, and d/dcell."""
    rng = np.random.default_rng(seed)
    n = PROFILE_LEN
    k = np.fft.rfftfreq(n)
    k[0] = 1.0
    amp = k ** (-1.0) * (1.0 - np.exp(-((k * 100.0) ** 2))) * np.exp(-((k * 8.0) ** 2))
    amp[0] = 0.0
    spec = (rng.standard_normal(amp.shape) + 1j * rng.standard_normal(amp.shape)) * amp
    f = np.fft.irfft(spec, n=n)
    g = np.fft.irfft(spec * (2j * np.pi * k), n=n)
    sd = f.std()
    t = np.stack([f / sd, g / sd], axis=-1).astype(np.float32)
    t.flags.writeable = False
    return t
