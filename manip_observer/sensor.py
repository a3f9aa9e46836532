"""The potentiometer model of section V.B: Gaussian noise, optional quantization."""

from typing import Optional, Sequence

import numpy as np


class Potentiometer:
    """
    Measured position = true position + N(0, sigma^2) noise, then optional N-bit quantization.

    The paper's value is sigma = 0.0818 degrees. Quantization rounds to the nearest of 2^bits
    levels spread over [low, high] per joint, and saturates at the ends.
    """

    def __init__(self, n: int, noise_stddev_deg: float = 0.0818, seed: Optional[int] = 0,
                 bits: int = 0, low: Optional[Sequence[float]] = None,
                 high: Optional[Sequence[float]] = None):
        """
        Create the sensor for ``n`` joints.

        :param n: joint count
        :param noise_stddev_deg: sigma of the noise (degrees), >= 0
        :param seed: random seed (same seed, same noise sequence)
        :param bits: quantization bits; 0 for none
        :param low: range start per joint (rad), needed with ``bits``
        :param high: range end per joint (rad), needed with ``bits``
        """
        if noise_stddev_deg < 0.0 or not np.isfinite(noise_stddev_deg):
            raise ValueError(f'noise_stddev_deg: must be finite and >= 0, got {noise_stddev_deg}')
        self.n = n
        self.sigma = np.deg2rad(noise_stddev_deg)  # rad
        self.rng = np.random.default_rng(seed)
        self.bits = int(bits)
        if self.bits:
            if low is None or high is None:
                raise ValueError('quantization: a range (low, high) is needed')
            self.low = np.broadcast_to(np.asarray(low, dtype=float), (n,)).copy()
            self.high = np.broadcast_to(np.asarray(high, dtype=float), (n,)).copy()
            if np.any(self.high <= self.low):
                raise ValueError('quantization: high must exceed low')
            self.step = (self.high - self.low) / (2**self.bits - 1)  # rad per count

    def measure(self, q_true: np.ndarray) -> np.ndarray:
        """Return one noisy (and quantized) measurement of ``q_true`` (rad)."""
        q = q_true + self.sigma * self.rng.standard_normal(self.n)
        if self.bits:
            counts = np.clip(np.round((q - self.low) / self.step), 0, 2**self.bits - 1)
            q = self.low + counts * self.step
        return q
