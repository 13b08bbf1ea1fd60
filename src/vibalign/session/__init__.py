"""Sessions: the results object, crash-safe recording and replay."""

from ._records import Acquisition, SessionSink

__all__ = ["Acquisition", "SessionSink"]
