"""The :class:`Session` results object."""

from __future__ import annotations

from typing import Any

import numpy as np

from ._records import Acquisition

__all__ = ["Session"]


class Session:
    """What happened in one run: metadata, configuration, one record per acquisition.

    Parameters
    ----------
    meta : dict
        Facts about the run (world, axis, versions, notes...).
    config : dict
        The full configuration the run used, as plain data.
    """

    def __init__(self, meta: dict[str, Any] | None = None, config: dict[str, Any] | None = None):
        self.meta: dict[str, Any] = dict(meta or {})
        self.config: dict[str, Any] = dict(config or {})
        self.acquisitions: list[Acquisition] = []
        self.status: str = "running"
        self.message: str = ""

    # -- SessionSink -------------------------------------------------------------------
    def begin(self, meta: dict[str, Any], config: dict[str, Any]) -> None:
        self.meta.update(meta)
        self.config.update(config)

    def add(self, acquisition: Acquisition) -> None:
        self.acquisitions.append(acquisition)

    def end(self, status: str, message: str = "") -> None:
        self.status = status
        self.message = message

    # -- labelled series -----------------------------------------------------------------
    def __len__(self) -> int:
        return len(self.acquisitions)

    @property
    def complete(self) -> bool:
        return self.status != "running"

    @property
    def positions(self) -> np.ndarray:
        return np.array([a.position for a in self.acquisitions], dtype=float)

    @property
    def energies(self) -> np.ndarray:
        return np.array([a.energy for a in self.acquisitions], dtype=float)

    @property
    def states(self) -> list[str]:
        return [a.state for a in self.acquisitions]

    @property
    def commands(self) -> np.ndarray:
        """(N, 3) array: requested, sent (after clipping) and made move per acquisition."""
        return np.array(
            [(a.command_requested, a.command_sent, a.move_made) for a in self.acquisitions],
            dtype=float,
        ).reshape(-1, 3)

    @property
    def frames_used(self) -> int:
        return sum(len(a.frames) for a in self.acquisitions if a.frames is not None)
