"""Optional compiled kernels (numba) for the simulator's per-pose hot loops.

The numpy code in :mod:`._world` is the reference and the default tested path.  With
numba installed (``pip install "vibalign[fast]"``) and ``VIBALIGN_SIM_KERNELS=numba``
(or ``auto``, which uses numba when it imports), these loops run compiled instead:

* the shear basis of a world's tissue tiles (once per tile);
* the slab's scatterer set-up per pose (probe-frame position, cut to the grid, beam
  weight and slope, depth carrier, splat cell), one pass per scatterer instead of some
  thirty numpy passes;
* the tissue splat at the Chebyshev nodes (shear displacement, beam and carrier update,
  bilinear splat), without the four moment grids of the numpy path: per run of points a
  branch-free pass that LLVM vectorises, then the scattered adds;
* the PSF as a direct separable convolution (11 x 17 taps at the default preset) of
  the rows and columns returned, instead of the padded grids' batched FFT, with the node
  groups interpolated to the render's angles in the same pass;
* the grey frames (node mixing, noise, log compression, rounding) in one pass over
  rows of pixels, the ``(T, H, W)`` IQ stack never formed where no rigid motion
  shifts the frames, and a vectorised series for the ``log``.

They do the numpy path's arithmetic in the same precisions (float64 positions,
float32 displacements and weights), but not always in the same order (the splat adds
the four corners directly instead of combining moments; the depth carrier's
``sin``/``cos`` are a series within float32 rounding, and a carrier phase under 1 rad
is a Taylor series; the PSF is summed directly, not by FFT; the frames' log is within 3
ulps, not numpy's), so the images and
grey levels agree to float32 rounding (a grey level apart in under 0.1 % of pixels),
not bit for bit (``tests/test_sim.py`` checks the agreement when numba is installed).
The kernels are compiled on first use and cached next to this file (numba's
``cache=True``); a new process loads them in about a second.
"""

from __future__ import annotations

import functools
import os

from .._errors import ConfigError

__all__ = ["ENV_VAR", "kernels"]

#: Environment variable choosing the kernels: "numpy" (default), "numba" or "auto".
ENV_VAR = "VIBALIGN_SIM_KERNELS"


def kernels():
    """The compiled kernels (a namespace) when the environment asks for them, else None.

    Raises
    ------
    ConfigError
        For an unknown ``VIBALIGN_SIM_KERNELS`` value, or ``numba`` without numba.
    """
    mode = os.environ.get(ENV_VAR, "numpy").strip().lower() or "numpy"
    if mode == "numpy":
        return None
    if mode not in ("numba", "auto"):
        raise ConfigError(f"{ENV_VAR}: use numpy, numba or auto, got {mode!r}")
    try:
        return _compiled()
    except ImportError:
        if mode == "auto":
            return None
        raise ConfigError(
            f"{ENV_VAR}=numba needs numba: pip install 'vibalign[fast]' (or unset {ENV_VAR})"
        ) from None


@functools.lru_cache(maxsize=1)
def _compiled():
    """The kernels module (compiled on first call of each kernel, then from numba's cache)."""
    from . import _numba_kernels

    return _numba_kernels
