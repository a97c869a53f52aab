"""What the bag and UFF exports rely on without their extras: continuous quaternions, the core
importing neither rosbags nor pyuff, and the missing extras named."""

from __future__ import annotations

import re
import subprocess
import sys
from typing import Any

import numpy as np

from ldvtool.core.se3 import continuous_quaternions, quaternion_to_rotation, se3_exp


def test_continuous_quaternions_keep_the_side_of_the_one_before() -> None:
    rng = np.random.default_rng(11)
    for _ in range(5):
        w = rng.normal(size=3) * 4.0
        R = se3_exp(np.tile(np.r_[w, 0, 0, 0], (200, 1)), np.linspace(0, 3, 200))[:, :3, :3]
        q = continuous_quaternions(R)
        np.testing.assert_allclose(quaternion_to_rotation(q), R, atol=1e-12)
        assert np.all(np.einsum("ij,ij->i", q[1:], q[:-1]) > 0)
        # a continuation starts on the side of the quaternion it continues
        tail = continuous_quaternions(R[100:], before=q[99])
        np.testing.assert_allclose(tail, q[100:], atol=1e-12)
        np.testing.assert_allclose(continuous_quaternions(R[100:], before=-q[99]), -q[100:])
    assert continuous_quaternions(np.zeros((0, 3, 3))).shape == (0, 4)


def test_no_module_of_the_package_imports_an_optional_extra() -> None:
    """Every module of ldvtool imports without loading rosbags or pyuff: the extras are
    imported only inside the functions that use them."""
    code = (
        "import importlib, pkgutil, sys, ldvtool\n"
        "for m in pkgutil.walk_packages(ldvtool.__path__, 'ldvtool.'):\n"
        "    if not m.name.endswith('__main__'):\n"
        "        importlib.import_module(m.name)\n"
        "print(','.join(sorted(m for m in sys.modules if m.split('.')[0] in "
        "('rosbags', 'pyuff'))))"
    )
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == ""


def test_a_missing_extra_is_one_line_naming_it(monkeypatch: Any) -> None:
    import pytest

    from ldvtool.errors import LdvError
    from ldvtool.io import rosbag

    monkeypatch.setitem(sys.modules, "rosbags", None)
    with pytest.raises(LdvError, match=re.escape('pip install "ldvtool[ros]"')):
        rosbag.require_rosbags()
