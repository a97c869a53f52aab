"""Atomic writes: build a temporary file (or folder) beside the target, then rename it over the
target.

A reader never sees a half-written file, and a failed write leaves the old file (or none) in
place.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from collections.abc import Callable, Iterable, Iterator, Mapping
from pathlib import Path

from ldvtool.errors import InputFileError


def check_writable(*paths: str | os.PathLike[str] | None) -> None:
    """Raise :class:`InputFileError` now, before any work, for an output path whose folder does
    not exist or that is a folder (``None`` entries are skipped); the error is the one
    :func:`atomic_path` would give at the end."""
    for path in paths:
        if path is None:
            continue
        target = Path(path)
        directory = target.parent if str(target.parent) else Path(".")
        if not directory.is_dir():
            raise InputFileError(target, f"cannot write: folder {directory} does not exist")
        if target.is_dir():
            raise InputFileError(target, "cannot write: it is a folder")


def check_outputs(
    outputs: Mapping[str, str | os.PathLike[str] | None] | Iterable[str | os.PathLike[str] | None],
    *,
    force: bool = False,
    inputs: Mapping[str, str | os.PathLike[str] | None] | None = None,
) -> None:
    """Before any work, refuse outputs that would lose data (``None`` entries are skipped).

    ``outputs`` are paths, or a mapping of what each is (``"--output"``) to its path;
    ``inputs`` map what each input is (``"the recording"``, ``"--truth"``) to its path. In this
    order, each an :class:`InputFileError` naming the file: an output that is one of the inputs,
    even with ``force`` (``rec.csv: is also the recording, ...``); the same file for two
    outputs; an output that :func:`check_writable` refuses; an output that exists, unless
    ``force`` (``rec.csv: exists; give --force to replace it``).
    """
    named = list(outputs.items()) if isinstance(outputs, Mapping) else [("", p) for p in outputs]
    paths = [(name, Path(p)) for name, p in named if p is not None]
    for _, path in paths:
        for name, source in (inputs or {}).items():
            if source is not None and _same_file(path, Path(source)):
                raise InputFileError(
                    path, f"is also {name}, read by this command: an output cannot replace it"
                )
    for k, (_, path) in enumerate(paths):
        for name, other in paths[:k]:
            if _same_file(path, other):
                what = f"also {name}" if name else "given for two outputs"
                raise InputFileError(path, f"is {what}: each output needs a file of its own")
    check_writable(*(path for _, path in paths))
    if not force:
        for _, path in paths:
            if os.path.lexists(path):
                raise InputFileError(path, "exists; give --force to replace it")


def _same_file(a: Path, b: Path) -> bool:
    # samefile also sees hard links; resolve covers names of files that do not exist yet
    try:
        return a.resolve() == b.resolve() or os.path.samefile(a, b)
    except OSError:
        return False


@contextlib.contextmanager
def atomic_path(path: str | os.PathLike[str]) -> Iterator[Path]:
    """Yield a temporary path beside ``path``; on success it replaces ``path`` atomically.

    On any exception the temporary file is removed and ``path`` is left as it was.
    """
    target = Path(path)
    directory = target.parent if str(target.parent) else Path(".")
    if not directory.is_dir():
        raise InputFileError(target, f"cannot write: folder {directory} does not exist")
    fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=directory)
    os.close(fd)
    tmp = Path(tmp_name)
    # mkstemp creates the file private (0600); give it the permissions a new file would get,
    # or those of the file it replaces
    try:
        mode = target.stat().st_mode & 0o7777 if target.exists() else 0o666 & ~_umask()
        os.chmod(tmp, mode)
    except OSError:
        pass
    try:
        yield tmp
        with open(tmp, "rb+") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            tmp.unlink()
        raise


def check_output_folder(
    out: str | os.PathLike[str], inputs: Mapping[str, str | os.PathLike[str] | None] | None = None
) -> None:
    """Refuse, even with ``--force``, an output folder that must never be replaced: one that is
    not a folder, a symbolic link, the working folder or one of its ancestors, or one that holds
    one of ``inputs`` (what each is, ``"the calibration"``, to its path)."""
    target = Path(out)
    resolved = target.resolve()
    if os.path.lexists(target) and (target.is_symlink() or not target.is_dir()):
        raise InputFileError(target, "exists and is not a folder: refusing to replace it")
    cwd = Path.cwd().resolve()
    if resolved == cwd or resolved in cwd.parents:
        raise InputFileError(target, "is the working folder or holds it: refusing to replace it")
    for name, source in (inputs or {}).items():
        if source is not None and Path(source).resolve().is_relative_to(resolved):
            raise InputFileError(
                target, f"holds {name} {source}, read by this command: refusing to replace it"
            )


@contextlib.contextmanager
def staged_folder(
    out: str | os.PathLike[str], check: Callable[[Path], None] | None = None
) -> Iterator[Path]:
    """A temporary folder beside ``out`` to build it in, moved into place (replacing ``out``)
    when the block succeeds and removed when it fails, so that ``out`` is never half-written.

    ``out`` is refused as :func:`check_output_folder` does; ``check(out)``, when given, runs
    again right before an existing ``out`` is removed (it raises to keep it)."""
    target = Path(out)
    check_output_folder(target)
    parent = target.resolve().parent
    if not parent.is_dir():
        raise InputFileError(target, f"cannot write: folder {parent} does not exist")
    tmp = Path(tempfile.mkdtemp(prefix=f".{target.name}.", dir=parent))
    try:
        # mkdtemp makes the folder private (0700); give it the permissions of a new folder
        os.chmod(tmp, 0o777 & ~_umask())
        yield tmp
        if target.exists():
            check_output_folder(target)
            if check is not None:
                check(target)
            shutil.rmtree(target)
        os.replace(tmp, target)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def _umask() -> int:
    # /proc tells the umask without changing it (os.umask would, for a moment, in every thread)
    try:
        with open("/proc/self/status", encoding="ascii") as fh:
            for line in fh:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    current = os.umask(0o022)
    os.umask(current)
    return current


def cannot_write(path: str | os.PathLike[str], exc: OSError) -> InputFileError:
    """The error for a write to ``path`` that failed with ``exc``."""
    return InputFileError(path, f"cannot write: {exc.strerror or exc}")


def write_text_atomic(path: str | os.PathLike[str], text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    try:
        with atomic_path(path) as tmp:
            tmp.write_text(text, encoding="utf-8")
    except OSError as exc:
        raise cannot_write(path, exc) from exc
