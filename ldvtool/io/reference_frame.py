"""A known transform ``T_R_W`` from a tracker's world frame W to the rig's frame R, from a file.

``--reference-frame FILE`` (``replay``, ``refine``) reads it, so that only the clock offset of a
tracker's reference is estimated. The file is YAML (JSON is YAML too)::

    format: ldvtool-reference-frame      # optional
    version: 1                           # optional
    rotation_matrix: [[1, 0, 0], [0, 1, 0], [0, 0, 1]]   # R of T_R_W: W's axes in R
    translation_mm: [0.0, 0.0, 2000.0]   # p of T_R_W: W's origin in R, mm

The rotation may instead be ``quaternion_xyzw: [qx, qy, qz, qw]`` (unit) or
``rotation_vector_rad: [rx, ry, rz]``: exactly one of the three. The ``reference.frame`` object
that ``replay --json`` and ``refine --json`` print (its sigmas, ``given``, ``rows`` and
``residual_rms`` are accepted and not used) is such a file, and so is the whole ``--json``
object: its ``reference.frame`` is read. Every problem is one :class:`InputFileError` naming the
key.
"""

from __future__ import annotations

import os
from typing import Any

import numpy as np

from ldvtool._arrays import FloatArray
from ldvtool.errors import InputFileError

FORMAT_NAME = "ldvtool-reference-frame"
ROTATION_KEYS = ("rotation_matrix", "quaternion_xyzw", "rotation_vector_rad")
#: Keys of the ``reference.frame`` output that the file may carry, not read.
REPORTED_KEYS = ("rotation_sigma_rad", "translation_sigma_mm", "given", "rows", "residual_rms")
KNOWN_KEYS = ("format", "version", *ROTATION_KEYS, "translation_mm", *REPORTED_KEYS)
#: How far from orthonormal (max |R^T R - I|) a rotation matrix, and from 1 a quaternion's
#: norm, may be: a matrix printed with six decimals passes.
ROTATION_TOL = 1e-5


def _numbers(value: Any, shape: tuple[int, ...], path: str, key: str) -> FloatArray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        arr = np.zeros(0)
    if isinstance(value, (str, bytes)) or arr.shape != shape or not np.all(np.isfinite(arr)):
        want = " x ".join(str(n) for n in shape)
        raise InputFileError(path, f"{key}: expected {want} finite numbers, got {value!r}")
    return arr


def parse_reference_frame(doc: Any, path: str | os.PathLike[str]) -> FloatArray:
    """``T_R_W`` (4, 4), mm, from a parsed document (see the module docstring)."""
    from ldvtool.core.se3 import quaternion_to_rotation, so3_exp
    from ldvtool.io.keys import key_name, unknown_key_message

    p = str(path)
    saved = isinstance(doc, dict) and isinstance(doc.get("reference"), dict)
    if saved and "frame" in doc["reference"]:
        doc = doc["reference"]["frame"]  # a saved --json of replay or refine
        if doc is None:
            raise InputFileError(p, "reference.frame: null (that run had no tracker's frame)")
    if not isinstance(doc, dict):
        raise InputFileError(p, "expected a mapping with rotation_matrix and translation_mm")
    for key in doc:
        if str(key) not in KNOWN_KEYS:
            raise InputFileError(p, f"{key_name(key)}: {unknown_key_message(key, KNOWN_KEYS)}")
    if "format" in doc and doc["format"] != FORMAT_NAME:
        raise InputFileError(p, f"format: expected {FORMAT_NAME}, got {doc['format']!r}")
    if "version" in doc and doc["version"] != 1:
        raise InputFileError(p, f"version: this ldvtool reads version 1, got {doc['version']!r}")
    given = [k for k in ROTATION_KEYS if k in doc]
    if len(given) != 1:
        what = "none" if not given else ", ".join(given)
        raise InputFileError(p, f"give exactly one of {', '.join(ROTATION_KEYS)} (got {what})")
    key = given[0]
    if key == "rotation_matrix":
        R = _numbers(doc[key], (3, 3), p, key)
        err = float(np.max(np.abs(R.T @ R - np.eye(3))))
        if err > ROTATION_TOL or np.linalg.det(R) < 0:
            why = "a reflection" if np.linalg.det(R) < 0 else f"not orthonormal (by {err:.2g})"
            raise InputFileError(p, f"{key}: not a rotation matrix: {why}")
        # re-orthonormalised (the nearest rotation), as a matrix printed to a few decimals is not
        U, _, Vt = np.linalg.svd(R)
        R = U @ Vt
    elif key == "quaternion_xyzw":
        q = _numbers(doc[key], (4,), p, key)
        if abs(float(np.linalg.norm(q)) - 1.0) > ROTATION_TOL:
            raise InputFileError(p, f"{key}: not a unit quaternion (norm {np.linalg.norm(q):.6g})")
        R = quaternion_to_rotation(q)
    else:
        R = so3_exp(_numbers(doc[key], (3,), p, key))
    if "translation_mm" not in doc:
        raise InputFileError(p, "translation_mm: missing (W's origin in the rig's frame, mm)")
    t = _numbers(doc["translation_mm"], (3,), p, "translation_mm")
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def load_reference_frame(path: str | os.PathLike[str]) -> FloatArray:
    """Read ``T_R_W`` (4, 4), mm, from a YAML or JSON file; one :class:`InputFileError` for
    every problem (missing or unreadable file, not YAML, a bad or unknown key)."""
    from ldvtool.io.calibration import load_yaml_text
    from ldvtool.io.files import decode_text, read_input_bytes

    raw = read_input_bytes(path, "a reference frame file")
    return parse_reference_frame(load_yaml_text(decode_text(path, raw), path), path)


def reference_frame_document(T_R_W: FloatArray) -> dict[str, Any]:
    """The file's content for a ``T_R_W`` (4, 4), for writing one (``format`` and ``version``
    included)."""
    T = np.asarray(T_R_W, dtype=np.float64)
    return {
        "format": FORMAT_NAME,
        "version": 1,
        "rotation_matrix": T[:3, :3].tolist(),
        "translation_mm": T[:3, 3].tolist(),
    }


def with_reference_frame(reference: Any, path: str | os.PathLike[str] | None) -> Any:
    """The reference with the known ``T_R_W`` of ``path`` (``--reference-frame``), or as it is
    without one.

    Raises
    ------
    ldvtool.errors.OptionError
        ``path`` given for a twist table (already in the rig's frame), not a tracker's poses.
    InputFileError
        The file is bad (see :func:`load_reference_frame`).
    """
    import dataclasses

    from ldvtool.core.frame_align import TrackerReference
    from ldvtool.errors import OptionError

    if path is None:
        return reference
    if not isinstance(reference, TrackerReference):
        raise OptionError(
            "--reference-frame needs a tracker's poses as --reference (a twist table is in the "
            "rig's frame already)"
        )
    return dataclasses.replace(reference, T_R_W=load_reference_frame(path))
