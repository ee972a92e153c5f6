"""Heavy libraries loaded on first use: scipy and numba cost about 0.6 s to import, which ``forestseg --help``,
``forestseg CMD --help`` and ``import forestseg`` must not pay (the option tables are declared beside the
algorithms that import them).

``cKDTree = lazy_import("scipy.spatial", "cKDTree")`` stands for the class and imports it at the first call;
``@njit(cache=True)`` is numba's, compiled (and numba imported) at the first call of any kernel of the module.
"""
from __future__ import annotations

import functools
import importlib


class _LazyName:
    """A module attribute imported at its first use (call or attribute access)."""

    def __init__(self, module: str, name: str | None):
        self._where = (module, name)
        self._value = None

    def _load(self):
        if self._value is None:
            module, name = self._where
            loaded = importlib.import_module(module)
            self._value = getattr(loaded, name) if name else loaded
        return self._value

    def __call__(self, *args, **kwargs):
        return self._load()(*args, **kwargs)

    def __getattr__(self, attr):
        if attr.startswith("_"):
            raise AttributeError(attr)
        return getattr(self._load(), attr)


def lazy_import(module: str, name: str | None = None):
    """`module` (or its attribute `name`), imported when first used."""
    return _LazyName(module, name)


def prange(*args):
    """numba's ``prange`` in a kernel of :func:`njit` (replaced by it when the module's kernels compile)."""
    return range(*args)


class _LazyKernel:
    def __init__(self, func, options):
        self.func, self.options, self.compiled = func, options, None
        functools.update_wrapper(self, func)

    def __call__(self, *args, **kwargs):
        if self.compiled is None:
            _compile_module(self.func.__globals__)
        if self.compiled is None:  # no longer in its module's globals (a test replaced it there)
            import numba

            self.compiled = numba.njit(**self.options)(self.func)
        return self.compiled(*args, **kwargs)


def _compile_module(namespace: dict) -> None:
    """Every kernel of a module made a numba dispatcher at once, in the module's globals, so that a kernel
    calling another one finds a dispatcher when numba compiles it (numba compiles at the first call)."""
    import numba

    for name, value in list(namespace.items()):
        if isinstance(value, _LazyKernel):
            if value.compiled is None:
                value.compiled = numba.njit(**value.options)(value.func)
            namespace[name] = value.compiled
        elif value is prange:
            namespace[name] = numba.prange


def njit(**options):
    """``numba.njit(**options)``, compiled at the first call of a kernel of the module."""
    return lambda func: _LazyKernel(func, options)
