"""The project's exception hierarchy.

Every error that a user can cause (a bad file, a bad option, a rig that cannot sense 6 DOF)
is an :class:`LdvError`. The command-line entry point turns it into one ``error: ...`` line on
stderr and exit status 1; anything else is a bug and keeps its traceback.
"""

from __future__ import annotations


class LdvError(Exception):
    """Base class of all errors a user can cause; its message is shown as ``error: <message>``."""


class InputFileError(LdvError):
    """A file is missing, unreadable or malformed.

    Parameters
    ----------
    path:
        The file concerned (shown first in the message).
    message:
        What is wrong, including the place in the file (``line 3``, ``beams[2].direction``).
    """

    def __init__(self, path: object, message: str) -> None:
        self.path = str(path)
        self.detail = message
        super().__init__(f"{self.path}: {message}")


class CalibrationError(InputFileError):
    """The calibration file is invalid; ``problems`` lists every ``(place, message)`` found."""

    def __init__(self, path: object, problems: list[tuple[str, str]]) -> None:
        self.problems = list(problems)
        parts = [f"{place}: {msg}" if place else msg for place, msg in self.problems]
        if len(parts) == 1:
            text = parts[0]
        else:
            text = f"{len(parts)} problems: " + "; ".join(parts)
        super().__init__(path, text)


class RecordingError(InputFileError):
    """A recording or a result table is invalid."""


class RigError(LdvError):
    """The rig cannot do what was asked (for example it cannot sense 6 DOF)."""


class OptionError(LdvError):
    """A command-line option has a value that is out of range or inconsistent with others."""


class SourceError(LdvError):
    """A data source failed: a device error, a timeout, a missing driver."""


class UnknownBeamError(LdvError, ValueError):
    """A beam id that the rig (the calibration) does not have.

    Parameters
    ----------
    beam_id:
        The id (kept as :attr:`beam_id`).
    """

    def __init__(self, beam_id: int) -> None:
        self.beam_id = int(beam_id)
        super().__init__(f"unknown beam id {self.beam_id}")
