"""The simulated world: a vibrating needle in tissue under a robot-held linear probe.

A 3-D convolution (COLE / Bamber-Dickinson) model: point scatterers in tissue, strong
reflectors on the needle shaft, a Gaussian in-plane PSF on an IQ carrier, a tabulated
lens-focused elevation beam with side lobes, and a quasi-static shear field around the
turning shaft.  See ``docs/simulator.md``.

>>> from vibalign.sim import SimWorld
>>> world = SimWorld.create(seed=0, offset_mm=1.0, preset="small")
>>> batch = world.source.acquire(60)
"""

from ._beam import ElevationBeam, elevation_profile
from ._config import PRESETS, ImagingConfig, NuisanceConfig, RobotConfig, SceneConfig
from ._devices import SimFrameSource, SimProbeRobot, SimVibrator
from ._sequence import (
    SweepResult,
    attenuation_sweep,
    plot_attenuation,
    plot_montage,
    simulate_sequence,
    write_sequence,
)
from ._world import SimWorld

__all__ = [
    "PRESETS",
    "ElevationBeam",
    "ImagingConfig",
    "NuisanceConfig",
    "RobotConfig",
    "SceneConfig",
    "SimFrameSource",
    "SimProbeRobot",
    "SimVibrator",
    "SimWorld",
    "SweepResult",
    "attenuation_sweep",
    "elevation_profile",
    "plot_attenuation",
    "plot_montage",
    "simulate_sequence",
    "write_sequence",
]
