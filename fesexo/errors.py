"""The one exception tree of fesexo; the CLI maps each class to an exit code and a hint."""

from __future__ import annotations


class FesexoError(Exception):
    """Root of every error fesexo raises on purpose.

    ``hint`` says what the operator should do about it; the CLI prints it beside the message.
    """

    exit_code = 1

    def __init__(self, message: str, hint: str = "") -> None:
        super().__init__(message)
        self.message = message
        self.hint = hint

    def __str__(self) -> str:
        return self.message


class ConfigError(FesexoError):
    """Bad protocol file, trajectory file or command argument: nothing was written."""

    exit_code = 2


class DeviceError(FesexoError):
    """A device misbehaved or could not be reached."""

    exit_code = 4


class JointZeroError(DeviceError):
    """The drive has no joint zero, or reads off the stored one at the reference posture (it lost
    its zero at a power-up, or the transmission slipped): the rig refuses to arm."""


class ProtocolError(DeviceError):
    """Bytes from a device (or for one) that do not form a valid message of its wire protocol."""


class SafetyStop(FesexoError):
    """The safety supervisor put the rig into the safe state."""

    exit_code = 3


class OperatorStop(FesexoError):
    """The operator chose to stop (e.g. at a rest break); everything finished is saved."""

    exit_code = 1


class CalibrationError(FesexoError):
    """A calibration step could not measure what it needs from this subject on this rig; the steps
    before it are kept in the session file, and the wizard resumes at this one."""

    exit_code = 5


class SessionError(FesexoError):
    """A session file is missing, corrupt, foreign or of an unsupported version."""

    exit_code = 2
