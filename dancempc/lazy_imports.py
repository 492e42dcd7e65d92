"""NumPy's rarely used submodules made lazy before SciPy imports (the command line only).

SciPy's vendored ``array_api_compat`` copies NumPy's namespace when any SciPy submodule is
imported: ``hasattr(numpy, name)`` for every public name, which makes NumPy import each lazy
submodule it names -- ``numpy.f2py`` (its Fortran parser) and ``numpy.testing`` among them,
about 60 ms of CPU in every ``dancempc compare`` (issue 13), for modules the command never uses.
:func:`defer_numpy_extras` registers those two as :class:`importlib.util.LazyLoader` modules
first: the copy then finds them without loading them, and the first real use of either
(``numpy.testing.assert_allclose``, ``import numpy.f2py``) loads it as usual.
"""

from __future__ import annotations

import importlib.util
import sys

__all__ = ["DEFERRED", "defer_numpy_extras"]

DEFERRED = ("numpy.f2py", "numpy.testing")
"""The submodules :func:`defer_numpy_extras` makes lazy."""


def defer_numpy_extras() -> list[str]:
    """Register :data:`DEFERRED` as lazy modules (those not imported yet); their names.

    Imports NumPy. A submodule already imported, or one that cannot be found, is left as it is.
    """
    import numpy

    deferred = []
    for name in DEFERRED:
        if name in sys.modules:
            continue
        spec = importlib.util.find_spec(name)
        if spec is None or spec.loader is None:
            continue
        spec.loader = importlib.util.LazyLoader(spec.loader)
        module = importlib.util.module_from_spec(spec)
        sys.modules[name] = module
        spec.loader.exec_module(module)
        setattr(numpy, name.rpartition(".")[2], module)
        deferred.append(name)
    return deferred
