"""Unknown keys in the files ldvtool reads: which are misspellings, and of what.

A key a reader does not know is either a misspelt known key (``setle_s`` for ``settle_s``),
which would silently leave the setting at its default, or something the user keeps in the file
for their own purposes (``lab_notes``). Sections the tool reads allow no unknown key at all;
elsewhere (top-level sections of the calibration file, a beam's own keys, recording metadata) a
key is taken for a misspelling when :func:`difflib.get_close_matches` finds a known key within
:data:`TYPO_CUTOFF` of it, and is otherwise kept and named in a warning.
"""

from __future__ import annotations

import difflib
from collections.abc import Iterable, Sequence

#: Similarity (difflib's ratio) from which an unknown key is taken for a misspelt known one:
#: one letter left out, added or changed, or two swapped, in a word of four letters or more.
TYPO_CUTOFF = 0.75
#: Similarity from which a known key is suggested for an unknown one.
SUGGEST_CUTOFF = 0.6


def nearest_key(key: object, known: Iterable[str], cutoff: float = SUGGEST_CUTOFF) -> str | None:
    """The known key most like ``key`` (difflib's ratio at least ``cutoff``), or None."""
    found = difflib.get_close_matches(str(key), list(known), n=1, cutoff=cutoff)
    return found[0] if found else None


def is_typo(key: object, known: Iterable[str]) -> bool:
    """Whether ``key`` is an unknown key close enough to a known one to be a misspelling."""
    known = list(known)
    return str(key) not in known and nearest_key(key, known, TYPO_CUTOFF) is not None


def unknown_keys(keys: Iterable[object], known: Sequence[str]) -> list[str]:
    """The keys (as text) that are not in ``known``, in their order."""
    return [str(k) for k in keys if str(k) not in known]


def unknown_key_message(key: object, known: Sequence[str], what: str = "key") -> str:
    """``unknown key (did you mean `settle_s`?)``, or with no close match the known keys."""
    near = nearest_key(key, known)
    if near is not None:
        return f"unknown {what} (did you mean `{near}`?)"
    return f"unknown {what}; expected one of {', '.join(known)}"


def key_name(key: object) -> str:
    """A key as a place names it: as is, or quoted when it is empty, has surrounding spaces or
    characters that do not print (a line break would break the one-line error)."""
    text = str(key)
    return text if text and text.isprintable() and text.strip() == text else repr(text)
