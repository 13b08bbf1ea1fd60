"""The ``vibalign`` command line: a thin layer that parses and calls the library.

Each command group lives in its own module with a ``register(app)`` function.
"""

from __future__ import annotations

import warnings

import typer

from .. import __version__
from .._errors import VibalignWarning
from . import _common, _energy, _hardware, _locate, _monitor, _restore, _session, _sim, _study

__all__ = ["app", "main"]

app = typer.Typer(
    name="vibalign",
    help="Vibration-based needle alignment for robotic ultrasound.",
    no_args_is_help=True,
    add_completion=False,
    pretty_exceptions_enable=False,
)


def _version(value: bool) -> None:
    if value:
        print(f"vibalign {__version__}")
        raise typer.Exit()


@app.callback()
def _root(
    version: bool = typer.Option(
        False, "--version", callback=_version, is_eager=True, help="Print the version and exit."
    ),
) -> None:
    """Vibration-based needle alignment for robotic ultrasound."""
    _one_line_warnings()


def _one_line_warnings() -> None:
    """The library's :class:`VibalignWarning` as one ``vibalign: warning:`` line on stderr."""
    shown = warnings.showwarning
    if getattr(shown, "_vibalign", False):
        return

    def show(message, category, filename, lineno, file=None, line=None):
        if issubclass(category, VibalignWarning):
            _common.warn(str(message).splitlines()[0])
        else:
            shown(message, category, filename, lineno, file, line)

    show._vibalign = True
    warnings.showwarning = show


for _module in (_energy, _locate, _sim, _restore, _session, _hardware, _monitor, _study):
    _module.register(app)


def main() -> None:
    app()
