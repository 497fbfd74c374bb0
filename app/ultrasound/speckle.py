"""Tissue-fixed scatterers: a seeded, continuous complex Gaussian field of world position.

No volume is stored. World space is cut into cubic cells of side `cell`; each cell corner gets a
complex Gaussian amplitude from an integer hash of its indices (a lookup into a seeded table), and
a point's amplitude is the trilinear blend of its cell's 8 corners, divided by the root of the sum
of squared weights. That normalisation keeps the variance exactly 1 everywhere (plain trilinear
blending would dim the middle of each cell and print the lattice as bands in the image), so the
field is a stationary, circular complex Gaussian: the demodulated (IQ) reflectivity of tissue whose
sub-resolution scatterers have random phases. Being a function of world position only, the speckle
stays put as the probe moves, and it is continuous, so sub-pixel motion does not make it boil.
"""

from __future__ import annotations

import numpy as np

from ._validate import UltrasoundParameterError, positive

_TABLE_BITS = 16  # 65 536 complex amplitudes = 512 kB: fits in L2, no visible repetition.
# Large odd multipliers for the index hash (Teschner et al. 2003 primes; Knuth's golden ratio).
_P1 = np.uint32(73856093)
_P2 = np.uint32(19349663)
_P3 = np.uint32(83492791)
_GOLDEN = np.uint32(0x9E3779B1)
_SHIFT = np.uint32(32 - _TABLE_BITS)


class SpeckleField:
    """Seeded complex Gaussian scatterer amplitude as a function of world position.

    Args:
        seed: Seed of the amplitude table and of the hash; same seed, same field.
        cell: Side of the lattice cells in [m] (the correlation length of the scatterers).
    """

    def __init__(self, *, seed: int = 0, cell: float = 1.5e-4) -> None:
        if isinstance(seed, bool) or not isinstance(seed, int | np.integer) or seed < 0:
            raise UltrasoundParameterError(f"seed must be an integer ≥ 0, got {seed!r}")
        self.seed = int(seed)
        self.cell = positive("cell", cell, " m")
        rng = np.random.default_rng(self.seed)
        n = 1 << _TABLE_BITS
        # E|a|² = 1: real and imaginary parts each of variance 1/2.
        table = rng.normal(scale=np.sqrt(0.5), size=(2, n)).astype(np.float32)
        self._re, self._im = table[0].copy(), table[1].copy()
        self._salt = np.uint32(rng.integers(0, 2**32, dtype=np.uint64))

    def __call__(self, x: np.ndarray, y: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Amplitudes at world points.

        Args:
            x, y, z: World coordinates in [m], arrays of one shape (float32 is fastest).

        Returns:
            complex64 array of that shape, circular Gaussian with E|a|² = 1.
        """
        re, im = self.components(x, y, z)
        return (re + 1j * im).astype(np.complex64)

    def components(
        self, x: np.ndarray, y: np.ndarray, z: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Real and imaginary parts of the amplitudes, float32 arrays of x's shape."""
        shape = np.shape(x)
        inv = np.float32(1.0 / self.cell)
        hashes: list[tuple[np.ndarray, np.ndarray]] = []
        fracs: list[tuple[np.ndarray, np.ndarray]] = []
        norm = np.ones(shape, dtype=np.float32)
        for coord, prime in ((x, _P1), (y, _P2), (z, _P3)):
            q = np.multiply(coord, inv, dtype=np.float32)
            floor = np.floor(q)
            f = np.subtract(q, floor, out=q)
            g = 1.0 - f
            h0 = floor.astype(np.int32).view(np.uint32)
            h0 *= prime
            hashes.append((h0, h0 + prime))
            fracs.append((g, f))
            norm *= f * f + g * g
        (hx0, hx1), (hy0, hy1), (hz0, hz1) = hashes
        (gx, fx), (gy, fy), (gz, fz) = fracs
        hz0 ^= self._salt  # folds the seed into every corner's hash
        hz1 ^= self._salt
        # In-place arithmetic on a few scratch arrays: ~100 passes over the grid per call.
        re, im = np.zeros(shape, np.float32), np.zeros(shape, np.float32)
        hxy, h, t = (np.empty(shape, np.uint32) for _ in range(3))
        wxy, w, v = (np.empty(shape, np.float32) for _ in range(3))
        index = np.empty(shape, np.intp)
        for hx, wx in ((hx0, gx), (hx1, fx)):
            for hy, wy in ((hy0, gy), (hy1, fy)):
                np.bitwise_xor(hx, hy, out=hxy)
                np.multiply(wx, wy, out=wxy)
                for hz, wz in ((hz0, gz), (hz1, fz)):
                    np.bitwise_xor(hxy, hz, out=h)
                    np.right_shift(h, np.uint32(15), out=t)
                    h ^= t
                    h *= _GOLDEN
                    h >>= _SHIFT
                    # numpy gathers slowly with uint32 indices, at full speed with intp ones.
                    index[...] = h
                    np.multiply(wxy, wz, out=w)
                    np.take(self._re, index, out=v)
                    v *= w
                    re += v
                    np.take(self._im, index, out=v)
                    v *= w
                    im += v
        scale = np.sqrt(norm, out=norm)
        re /= scale
        im /= scale
        return re, im
