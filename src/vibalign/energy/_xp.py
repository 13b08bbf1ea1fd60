"""Where the energy is computed: the array module (``xp``) of a device name.

``"cpu"`` is numpy (the default, and the tested path); ``"cuda"`` is CuPy on the current
CUDA device, imported only when asked for (``pip install cupy-cuda12x``, the build that
matches the CUDA driver).  The device code is written once against ``xp`` -- it uses
only functions numpy and CuPy share -- so the tests run it with numpy as the module.
"""

from __future__ import annotations

from types import ModuleType

import numpy as np

from .._errors import InputError

__all__ = ["DEVICES", "array_module", "check_device", "to_host"]

#: Device names the energy accepts.
DEVICES = ("cpu", "cuda")


def check_device(device) -> str:
    """Validate a device name (``"cpu"`` or ``"cuda"``) and return it in lower case."""
    name = str(device).strip().lower()
    if name not in DEVICES:
        raise InputError(f"device: expected one of {', '.join(DEVICES)}, got {device!r}")
    return name


def array_module(device="cpu") -> ModuleType:
    """The array module for ``device``: numpy for ``"cpu"``, CuPy for ``"cuda"``.

    Raises
    ------
    InputError
        ``"cuda"`` without CuPy, or without a usable CUDA GPU (one line naming the fix).
    """
    if check_device(device) == "cpu":
        return np
    try:
        import cupy
    except ImportError:
        raise InputError(
            "device cuda: CuPy is not installed; pip install cupy-cuda12x (or cupy-cuda11x, "
            "matching the CUDA driver), or use --device cpu"
        ) from None
    try:
        count = int(cupy.cuda.runtime.getDeviceCount())
    except Exception as exc:  # CUDARuntimeError, a missing driver library, ...
        raise InputError(
            f"device cuda: no usable CUDA GPU ({type(exc).__name__}: {exc}); use --device cpu"
        ) from None
    if count < 1:
        raise InputError("device cuda: CuPy found no CUDA GPU; use --device cpu")
    return cupy


def to_host(a) -> np.ndarray:
    """A numpy array of ``a`` (a CuPy array is copied from the GPU)."""
    get = getattr(a, "get", None)
    return np.asarray(get() if callable(get) else a)
