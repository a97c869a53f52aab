"""Reading input files with one clear error for each way it can fail."""

from __future__ import annotations

import codecs
import os
from pathlib import Path

from ldvtool.errors import InputFileError

#: The byte-order marks of UTF-16 text (what "Unicode text" from some editors starts with).
UTF16_BOMS = (codecs.BOM_UTF16_LE, codecs.BOM_UTF16_BE)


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


def one_line(message: object) -> str:
    """A message (an exception's) on one line: runs of white space, newlines among them, made
    one space."""
    return " ".join(str(message).split()) or type(message).__name__


def not_utf8(line: int, column: int, byte: int, start: bytes = b"") -> str:
    """What is wrong with a byte that is not UTF-8 text, and where it is.

    Parameters
    ----------
    line, column:
        Its place, from 1 (the column in characters, each byte that is not text counting one).
    byte:
        Its value.
    start:
        The file's first bytes, which tell UTF-16 text and binary files from text with a stray
        byte (only looked at when the byte is the file's first).
    """
    if line == 1 and column == 1:
        if start[:2] in UTF16_BOMS:
            return "line 1: UTF-16 text, not UTF-8: save the file as UTF-8"
        return f"line 1: not a text file (byte 0x{byte:02x} at column 1 is not UTF-8)"
    return f"line {line}: not UTF-8 text (byte 0x{byte:02x} at column {column})"


def decode_text(path: str | os.PathLike[str], raw: bytes) -> str:
    """The text of a file's bytes: UTF-8, with or without a byte-order mark (what spreadsheets
    and some editors save as "UTF-8"); :class:`InputFileError` naming the line and column of
    the first byte that is not UTF-8."""
    body = raw[len(codecs.BOM_UTF8) :] if raw.startswith(codecs.BOM_UTF8) else raw
    try:
        return body.decode("utf-8")
    except UnicodeDecodeError as exc:
        line_start = body.rfind(b"\n", 0, exc.start) + 1
        line = body.count(b"\n", 0, exc.start) + 1
        column = len(body[line_start : exc.start].decode("utf-8")) + 1
        raise InputFileError(path, not_utf8(line, column, body[exc.start], body)) from None
