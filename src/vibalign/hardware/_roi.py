"""A frame source's region of interest, shared by the capture card and OpenIGTLink sources.

The ROI is validated when the source is built, checked against the first frame's real size
on ``connect()`` (only then is the size known), and cropped from every frame after that.
"""

from __future__ import annotations

import numpy as np

from .._errors import InputError


def parse_roi(roi) -> tuple[int, int, int, int] | None:
    """``(x, y, w, h)`` in pixels as ints, or ``None``; one error line otherwise."""
    if roi is None:
        return None
    roi = tuple(int(v) for v in roi)
    if len(roi) != 4 or roi[0] < 0 or roi[1] < 0 or roi[2] <= 0 or roi[3] <= 0:
        raise InputError(f"roi must be (x, y, w, h) with w, h > 0, got {roi!r}")
    return roi


class RoiFrames:
    """Mixin: ``roi``, ``full_shape`` and ``frame_shape`` of a source that crops its frames.

    The source sets ``self.roi`` (through :func:`parse_roi`) and ``self._full_shape``
    (from its first frame).
    """

    roi: tuple[int, int, int, int] | None
    _full_shape: tuple[int, int]

    @property
    def frame_shape(self) -> tuple[int, int]:
        """``(H, W)`` of the delivered frames (the ROI's size when one is set)."""
        if self.roi is not None:
            return (self.roi[3], self.roi[2])
        return self._full_shape

    @property
    def full_shape(self) -> tuple[int, int]:
        """``(H, W)`` of the frames as the device delivers them, before the ROI."""
        return self._full_shape

    def _check_roi_fits(self, what: str, hint: str) -> None:
        """Raise if the ROI reaches outside the first frame (``what``: "frame", "image of X")."""
        if self.roi is None:
            return
        x, y, w, h = self.roi
        hh, ww = self._full_shape
        if x + w > ww or y + h > hh:
            raise InputError(
                f"roi {self.roi} reaches outside the {ww}x{hh} (width x height) {what}: "
                f"pick one inside it ({hint})"
            )

    def _crop(self, img: np.ndarray) -> np.ndarray:
        if self.roi is None:
            return img
        x, y, w, h = self.roi
        return img[y : y + h, x : x + w]
