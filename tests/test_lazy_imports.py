"""NumPy's f2py and testing stay unloaded through SciPy's import, and load on first use."""

from __future__ import annotations

import subprocess
import sys

from tests.conftest import REPO

_PROBE = """
import sys
from dancempc.lazy_imports import DEFERRED, defer_numpy_extras
assert defer_numpy_extras() == list(DEFERRED)
import scipy.linalg, scipy.sparse  # SciPy's array_api_compat copies numpy's namespace
names = ("numpy.f2py.crackfortran", "numpy.testing._private.utils")
loaded = [m for m in names if m in sys.modules]
assert loaded == [], loaded
import numpy as np
np.testing.assert_allclose([1.0], [1.0])  # the first use loads it
assert "numpy.testing._private.utils" in sys.modules
import numpy.f2py
assert callable(numpy.f2py.run_main) and "numpy.f2py.crackfortran" in sys.modules
assert defer_numpy_extras() == []  # (already imported: left as they are)
print("ok")
"""


def test_scipy_leaves_them_unloaded_and_a_use_loads_them() -> None:
    """In a fresh interpreter (this one has imported both already)."""
    out = subprocess.run(
        [sys.executable, "-c", _PROBE], capture_output=True, text=True, cwd=REPO, check=False
    )
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"


def test_without_the_deferral_scipy_loads_them() -> None:
    """The probe's premise: SciPy's import does load them otherwise."""
    probe = (
        "import sys, numpy, scipy.linalg; "
        "print('numpy.f2py.crackfortran' in sys.modules, 'numpy.testing' in sys.modules)"
    )
    out = subprocess.run(
        [sys.executable, "-c", probe], capture_output=True, text=True, cwd=REPO, check=True
    )
    assert out.stdout.split() == ["True", "True"]
