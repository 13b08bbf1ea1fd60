"""Helpers shared by the command modules: user-error handling and JSON output."""

from __future__ import annotations

import functools
import json
import os
import sys
from collections.abc import Callable
from typing import Annotated, Any, TypeVar

import typer

from .._errors import InputError, VibalignError
from .._json import json_safe

__all__ = ["echo_json", "fail", "read_token", "use_sim_kernels", "user_errors", "warn"]

F = TypeVar("F", bound=Callable[..., Any])

# Errors a user can cause and fix: printed as one line, exit code 2, no traceback.
USER_ERRORS: tuple[type[BaseException], ...] = (VibalignError, FileNotFoundError, PermissionError)


def fail(message: str, code: int = 2) -> typer.Exit:
    """Print ``vibalign: error: message`` on stderr and return the Exit to raise."""
    print(f"vibalign: error: {message}", file=sys.stderr)
    return typer.Exit(code)


def warn(message: str) -> None:
    print(f"vibalign: warning: {message}", file=sys.stderr)


def user_errors(func: F) -> F:
    """Decorator for commands: turn user errors into one stderr line and exit code 2."""

    @functools.wraps(func)
    def wrapper(*args, **kwargs):
        try:
            return func(*args, **kwargs)
        except USER_ERRORS as exc:
            msg = str(exc) or type(exc).__name__
            if isinstance(exc, OSError) and exc.filename:
                msg = f"{exc.strerror or msg}: {exc.filename}"
            raise fail(msg.splitlines()[0]) from None

    return wrapper  # type: ignore[return-value]


def progress_log(quiet: bool) -> Callable[[str], None] | None:
    """A long run's progress lines on stderr (stdout keeps the result); None when quiet."""
    return None if quiet else (lambda m: print(m, file=sys.stderr))


def echo_json(obj: Any) -> None:
    """Print exactly one JSON object on stdout (NaN and inf become null)."""
    sys.stdout.write(json.dumps(json_safe(obj), allow_nan=False) + "\n")
    sys.stdout.flush()


def read_token(path, env: str) -> str | None:
    """A shared token from a file (first line) or else the environment variable ``env``."""
    from .._errors import ConfigError

    if path is not None:
        try:
            with open(path, encoding="utf-8") as fh:
                text = fh.readline().strip()
        except OSError as exc:
            raise ConfigError(f"--token-file {path}: {exc.strerror or exc}") from None
        if not text:
            raise ConfigError(f"--token-file {path} is empty: write the token on its first line")
        return text
    return os.environ.get(env) or None


# Options that several commands read a recording with (one wording everywhere).
RECORDING_HELP = "Video, image folder, .npy/.npz, .h5, DICOM cine or ROS bag."
FpsOption = Annotated[
    float | None,
    typer.Option("--fps", help="Frame rate in Hz (overrides the file's; needed for .npy)."),
]
BandOption = Annotated[
    tuple[float, float],
    typer.Option("--band", help="Frequency band LO HI in Hz (open interval)."),
]
MotionOption = Annotated[
    str | None,
    typer.Option(
        "--motion",
        help="Tissue-motion handling of --metric tracked/lockin: rigid, or displacement "
        "(lockin: keeps the energy under a heartbeat-like motion).",
    ),
]
NormaliseOption = Annotated[
    bool,
    typer.Option(
        "--normalise-amplitude", help="--metric lockin: divide out the motor's measured amplitude."
    ),
]

BenchMetricOption = Annotated[
    str,
    typer.Option("--metric", help="Energy measured: paper (default), tracked, lockin or tapered."),
]

RegionOption = Annotated[
    str | None,
    typer.Option(
        "--region",
        help="Where E is averaged: the whole image (default) or 'shaft' (within 2 mm of the "
        "shaft located in each window's heatmap; keeps E's fall under tissue motion).",
    ),
]

EchoOption = Annotated[
    bool | None,
    typer.Option(
        "--echo/--no-echo",
        help="Read the needle's own B-mode echo about the energy's estimate and end at its "
        "peak (one axis, strategies flank and model; axis both: turned about the shaft's "
        "middle) (RestoreConfig.echo_refine; left out: the configuration's setting).",
    ),
]

SimKernelsOption = Annotated[
    str | None,
    typer.Option(
        "--sim-kernels",
        help="Simulator kernels: numpy (the default), numba (compiled, vibalign[fast]) or auto; "
        "for this run and the local workers it starts (remote Dask workers need "
        "VIBALIGN_SIM_KERNELS set where they run).",
    ),
]


SimDeviceOption = Annotated[
    str | None,
    typer.Option(
        "--sim-device",
        help="Where the simulator renders new poses: cpu (the default) or cuda (the tissue "
        "splat and FFTs on a GPU through CuPy: pip install cupy-cuda12x); for this run and "
        "the local workers it starts (remote Dask workers need VIBALIGN_SIM_DEVICE set).",
    ),
]


def use_sim_kernels(mode: str | None, *, device: str | None = None) -> None:
    """Select the simulator's kernels (and device) for this process and the worker
    processes it starts.

    The choices travel as the ``VIBALIGN_SIM_KERNELS`` and ``VIBALIGN_SIM_DEVICE``
    environment variables, which spawned pool workers and a local Dask cluster inherit.
    ``None`` leaves the environment as it is.
    """
    from ..sim._device import ENV_VAR as DEVICE_VAR
    from ..sim._device import sim_array_module
    from ..sim._kernels import ENV_VAR, kernels

    if mode is not None:
        if mode not in ("numpy", "numba", "auto"):
            raise InputError(f"--sim-kernels: use numpy, numba or auto, got {mode!r}")
        # fails here, with the install hint, when numba is asked for and missing
        _set_checked(ENV_VAR, mode, kernels)
    if device is not None:
        if device.strip().lower() not in ("cpu", "cuda"):
            raise InputError(f"--sim-device: use cpu or cuda, got {device!r}")
        _set_checked(DEVICE_VAR, device.strip().lower(), sim_array_module)


def _set_checked(name: str, value: str, check) -> None:
    """Set environment variable ``name``, and put it back if ``check()`` fails."""
    previous = os.environ.get(name)
    os.environ[name] = value
    try:
        check()
    except VibalignError:
        if previous is None:
            del os.environ[name]
        else:
            os.environ[name] = previous
        raise
