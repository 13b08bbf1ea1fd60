"""The package's exceptions.

Every user mistake raises one of these with a single-line message that names the
problem and the fix; the CLI prints that line and exits with code 2.
"""

from __future__ import annotations

__all__ = [
    "ConfigError",
    "DeviceError",
    "FrameTimeoutError",
    "InputError",
    "RobotFaultError",
    "SessionFormatError",
    "SourceEndedError",
    "StopRequested",
    "VibalignError",
    "VibalignWarning",
    "VibratorFaultError",
]


class VibalignError(Exception):
    """Base class of all vibalign errors."""


class InputError(VibalignError, ValueError):
    """Bad input data or arguments (wrong shape, non-finite values, unreadable file...)."""


class ConfigError(VibalignError, ValueError):
    """An invalid configuration value or file."""


class SessionFormatError(VibalignError, ValueError):
    """A session file that is corrupt, truncated or written by a newer layout version."""


class DeviceError(VibalignError, ConnectionError):
    """A hardware device could not be reached or stopped answering."""


class FrameTimeoutError(DeviceError):
    """A frame source delivered no frame within its timeout."""


class SourceEndedError(FrameTimeoutError):
    """A finite frame source (a replayed recording, a video file) has no frames left."""


class RobotFaultError(DeviceError):
    """The robot reported a fault (protective stop, e-stop, pose error, lost connection)."""


class VibratorFaultError(DeviceError):
    """The needle vibrator reported a fault or stopped answering."""


class StopRequested(Exception):
    """The operator (or a shutdown) asked a running loop to stop moving; not an error.

    Raised inside :func:`vibalign.control.restore` by a guarded device once Stop was
    pressed; ``restore`` then stops the robot and ends the session with status "stopped".
    """


class VibalignWarning(UserWarning):
    """Something works but not as it should, and the user can fix it (the message says how);
    the CLI prints it as one ``vibalign: warning:`` line."""
