"""Where the simulator renders a new pose: the CPU (default) or a CUDA GPU through CuPy.

``VIBALIGN_SIM_DEVICE=cuda`` (``--sim-device cuda`` on the command line) moves the
expensive part of a new pose to the GPU: the tissue splat at the Chebyshev nodes (the
scatterers' shear displacement, beam and carrier update, the four bilinear moments), the
node mixing and the PSF convolution (batched FFTs).  The slab's set-up (which scatterers,
their cells and weights) stays on the CPU, with numpy or the numba kernels, and its
arrays go to the GPU once per pose; the grey frames are made on the CPU from the
returned IQ images.  Needs CuPy (``pip install cupy-cuda12x``) and a GPU.

The device code is the numpy path's own (``_world``/``_imaging`` take the array module
from their arguments); only the scattered addition and the FFTs differ: CuPy has no
``add.at`` for complex numbers, so the moments are added as interleaved float32 pairs
with ``cupyx.scatter_add`` (atomic: the order of the additions, and so the last bits,
change from run to run), and the FFTs are cuFFT's.  The tests run this code with numpy
as the module (``tests/test_sim_device.py``); it has not been run on a GPU here.
"""

from __future__ import annotations

import os
from types import ModuleType

import numpy as np
import scipy.fft

from .._errors import ConfigError, InputError
from ..energy._core import fft_workers
from ..energy._xp import array_module, check_device

__all__ = [
    "ENV_VAR",
    "array_namespace",
    "fft2",
    "ifft2",
    "scatter_add",
    "sim_array_module",
]

#: Environment variable choosing where new poses are rendered: "cpu" (default) or "cuda".
ENV_VAR = "VIBALIGN_SIM_DEVICE"


def sim_array_module() -> ModuleType | None:
    """CuPy when ``VIBALIGN_SIM_DEVICE=cuda``, else ``None`` (the CPU path).

    Raises
    ------
    ConfigError
        An unknown device name, or ``cuda`` without CuPy or a GPU (one line, the fix).
    """
    name = os.environ.get(ENV_VAR, "cpu").strip().lower() or "cpu"
    try:
        if check_device(name) == "cpu":
            return None
        return array_module("cuda")
    except InputError as exc:  # the energy's wording names its own option
        raise ConfigError(f"{ENV_VAR}: {exc}".replace("--device cpu", "--sim-device cpu")) from None


def array_namespace(a) -> ModuleType:
    """numpy for a numpy array (or scalar), else CuPy (the module of a CuPy array)."""
    if isinstance(a, (np.ndarray, np.generic, int, float, complex)):
        return np
    import cupy

    return cupy


def scatter_add(target, idx, values) -> None:
    """``target[idx] += values`` with repeated indices summed (``numpy.add.at``), for a
    complex64 ``target`` of the array's own module: the real and imaginary parts are
    added as the interleaved float32 pairs of ``target``'s memory."""
    flat = target.view(np.float32)
    vals = values.ravel()
    if array_namespace(target) is np:
        add = np.add.at
    else:
        import cupyx

        add = cupyx.scatter_add
    add(flat, 2 * idx, vals.real)
    add(flat, 2 * idx + 1, vals.imag)


def fft2(xp: ModuleType, a):
    """2-D FFT over the last two axes, in place where the module allows."""
    if xp is np:
        return scipy.fft.fft2(a, axes=(1, 2), workers=fft_workers(), overwrite_x=True)
    return xp.fft.fft2(a, axes=(1, 2))


def ifft2(xp: ModuleType, a):
    """Inverse of :func:`fft2`."""
    if xp is np:
        return scipy.fft.ifft2(a, axes=(1, 2), workers=fft_workers(), overwrite_x=True)
    return xp.fft.ifft2(a, axes=(1, 2))
