"""The vibration-energy heatmap and metric."""

from ._core import bandpass_energy, energy_metric

__all__ = ["bandpass_energy", "energy_metric"]
