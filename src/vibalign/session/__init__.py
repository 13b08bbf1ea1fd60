"""Sessions: the results object, crash-safe recording and replay."""

from ._records import Acquisition, SessionSink
from ._session import Session

__all__ = ["Acquisition", "Session", "SessionSink"]
