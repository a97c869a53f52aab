"""Reading input files with one clear error for each way it can fail."""

from __future__ import annotations

import os
from pathlib import Path

from ldvtool.errors import InputFileError


def read_input_bytes(path: str | os.PathLike[str], kind: str) -> bytes:
    """The bytes of ``path``; :class:`InputFileError` when it is missing, a folder or unreadable.

    ``kind`` names what the file should be, for the folder message ("a calibration file").
    """
    p = Path(path)
    try:
        return p.read_bytes()
    except FileNotFoundError:
        raise InputFileError(p, "no such file") from None
    except IsADirectoryError:
        raise InputFileError(p, f"is a folder, not {kind}") from None
    except OSError as exc:
        raise InputFileError(p, f"cannot read: {exc.strerror or exc}") from None
