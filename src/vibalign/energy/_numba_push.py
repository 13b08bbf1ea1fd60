"""The compiled sliding-DFT update behind ``StreamingEnergy(kernels="numba")``.

Imported only by :mod:`._streaming`, and only when numba is installed
(``pip install "vibalign[fast]"``).  One pass over the pixels does what the numpy path
does in four (frame difference, its float64 conversion, one axpy per state array, the
ring-slot copy): each pixel's difference is formed in a register, so the memory traffic
is the frame, the ring slot and the state, read and written once.

The arithmetic is the numpy path's (the difference exact in float64, then
``re += c * d`` and ``im += s * d`` in float64); only whether a multiply-add is fused
may differ, which changes the state in the last bit, not the energy beyond 1e-15.
"""

from __future__ import annotations

import numba
import numpy as np

__all__ = ["sliding_dft_update"]


@numba.njit(cache=True, nogil=True, boundscheck=False)
def sliding_dft_update(new, old, re, im, cos_k, sin_k):
    """Replace ``old`` by ``new`` in place and add their difference to the state.

    new, old : (P,) ndarray
        The pushed frame and the ring slot it replaces (flattened, same length).
    re, im : (K, P) ndarray of float64
        The state ``Y_k`` (real and imaginary parts), updated in place.
    cos_k, sin_k : (K,) ndarray of float64
        ``cos`` and ``-sin`` of the slot's phase for each bin.
    """
    # bins outer, pixels inner: the pixel loop vectorises; the ring slot takes the new
    # frame in the last bin's pass (the difference is re-formed per bin: the frames are
    # the small arrays, the float64 state the large ones)
    last = re.shape[0] - 1
    for k in range(last):
        c, s, re_k, im_k = cos_k[k], sin_k[k], re[k], im[k]
        for i in range(new.size):
            d = np.float64(new[i]) - np.float64(old[i])
            re_k[i] += c * d
            im_k[i] += s * d
    c, s, re_k, im_k = cos_k[last], sin_k[last], re[last], im[last]
    for i in range(new.size):
        d = np.float64(new[i]) - np.float64(old[i])
        old[i] = new[i]
        re_k[i] += c * d
        im_k[i] += s * d
