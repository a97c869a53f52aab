"""--reference-frame files: a known T_R_W in YAML or JSON, every problem one error."""

from __future__ import annotations

import json

import numpy as np
import pytest

from ldvtool.core.frame_align import TrackerReference
from ldvtool.core.samples import TwistSeries
from ldvtool.core.se3 import rotation_to_quaternion, so3_exp, so3_log
from ldvtool.errors import InputFileError, OptionError
from ldvtool.io.reference_frame import (
    load_reference_frame,
    reference_frame_document,
    with_reference_frame,
)


def _T(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    T = np.eye(4)
    T[:3, :3] = so3_exp(rng.normal(size=3))
    T[:3, 3] = rng.normal(0, 1000, 3)
    return T


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.parametrize("form", ["rotation_matrix", "quaternion_xyzw", "rotation_vector_rad"])
def test_every_rotation_form_reads_back(tmp_path, seed, form):
    T = _T(seed)
    R = T[:3, :3]
    value = {
        "rotation_matrix": R.tolist(),
        "quaternion_xyzw": rotation_to_quaternion(R).tolist(),
        "rotation_vector_rad": so3_log(R).tolist(),
    }[form]
    p = tmp_path / "frame.yaml"
    p.write_text(f"{form}: {json.dumps(value)}\ntranslation_mm: {json.dumps(T[:3, 3].tolist())}\n")
    np.testing.assert_allclose(load_reference_frame(p), T, atol=1e-12)


def test_a_printed_matrix_and_a_saved_json_are_read(tmp_path):
    T = _T(3)
    doc = reference_frame_document(T)
    doc["rotation_matrix"] = np.round(T[:3, :3], 7).tolist()
    p = tmp_path / "frame.json"
    p.write_text(json.dumps(doc))
    got = load_reference_frame(p)
    np.testing.assert_allclose(got, T, atol=1e-6)
    np.testing.assert_allclose(got[:3, :3].T @ got[:3, :3], np.eye(3), atol=1e-12)
    frame = reference_frame_document(T)
    del frame["format"]
    frame.update(rotation_sigma_rad=[0, 0, 0], translation_sigma_mm=[0, 0, 0], given=False)
    frame.update(rows=10, residual_rms={})
    saved = {"recording": "rec.h5", "reference": {"offset_s": 0.01, "frame": frame}}
    p.write_text(json.dumps(saved))
    np.testing.assert_allclose(load_reference_frame(p), T, atol=1e-12)


@pytest.mark.parametrize(
    ("text", "message"),
    [
        (
            "rotation_matrx: [[1,0,0],[0,1,0],[0,0,1]]\ntranslation_mm: [0,0,0]\n",
            "rotation_matrx: unknown key (did you mean `rotation_matrix`?)",
        ),
        (
            "rotation_matrix: [[1,0,0],[0,1,0],[0,0,1]]\nrotation_vector_rad: [0,0,0]\n"
            "translation_mm: [0,0,0]\n",
            "give exactly one of",
        ),
        ("translation_mm: [0,0,0]\n", "(got none)"),
        ("rotation_matrix: [[1,0,0],[0,1,0],[0,0,1]]\n", "translation_mm: missing"),
        (
            "rotation_matrix: [[1,0,0],[0,1,0],[0,0,-1]]\ntranslation_mm: [0,0,0]\n",
            "not a rotation matrix: a reflection",
        ),
        (
            "rotation_matrix: [[1,0.1,0],[0,1,0],[0,0,1]]\ntranslation_mm: [0,0,0]\n",
            "not orthonormal",
        ),
        ("quaternion_xyzw: [0,0,0,2]\ntranslation_mm: [0,0,0]\n", "not a unit quaternion"),
        (
            "rotation_vector_rad: [0,0]\ntranslation_mm: [0,0,0]\n",
            "rotation_vector_rad: expected 3 finite numbers",
        ),
        (
            "rotation_vector_rad: [0,0,0]\ntranslation_mm: [0,.nan,0]\n",
            "translation_mm: expected 3 finite numbers",
        ),
        ("rotation_vector_rad: [0,0,0]\ntranslation_mm: 'a b c'\n", "translation_mm: expected"),
        (
            "format: ldvtool-calibration\nrotation_vector_rad: [0,0,0]\ntranslation_mm: [0,0,0]\n",
            "format: expected ldvtool-reference-frame",
        ),
        ("version: 2\nrotation_vector_rad: [0,0,0]\ntranslation_mm: [0,0,0]\n", "version"),
        ("[1, 2, 3]\n", "expected a mapping"),
        ("rotation_matrix: [[1,0,0]\n", "not valid YAML"),
        ('{"reference": {"frame": null}}', "reference.frame: null"),
    ],
)
def test_a_bad_file_is_one_error_naming_the_key(tmp_path, text, message):
    p = tmp_path / "frame.yaml"
    p.write_text(text)
    with pytest.raises(InputFileError) as info:
        load_reference_frame(p)
    assert message in str(info.value)
    assert str(info.value).startswith(str(p))
    assert "\n" not in str(info.value)


def test_a_missing_file_is_one_error(tmp_path):
    with pytest.raises(InputFileError, match="no such file"):
        load_reference_frame(tmp_path / "none.yaml")


def test_the_frame_goes_to_a_tracker_reference_only(tmp_path):
    T = _T(4)
    p = tmp_path / "frame.yaml"
    p.write_text(json.dumps(reference_frame_document(T)))
    series = TwistSeries(np.arange(3.0), np.zeros((3, 6)))
    ref = with_reference_frame(TrackerReference(series), p)
    np.testing.assert_allclose(ref.T_R_W, T, atol=1e-12)
    assert with_reference_frame(series, None) is series
    with pytest.raises(OptionError, match="needs a tracker's poses"):
        with_reference_frame(series, p)
