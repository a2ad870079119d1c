"""Numba's on-disk cache for the compiled kernels, keyed by the source of the whole package.

Numba checks only the file of a cached function; the kernels call functions of the other files of
this package (inlined into the cached code), so an edit there would leave a stale cache. The
locators below give every function of this package one stamp, the hash of all its `.py` files, and
otherwise behave as numba's own: `NUMBA_CACHE_DIR` if set, else the package's `__pycache__` when
it is writable, else the user-wide cache directory (an installed, read-only package; CI). They
must be installed before the first `njit(cache=True)` of the package runs: every kernel module
imports this one first.
"""

from __future__ import annotations

import functools
import hashlib
import os
from typing import Any

from numba.core import caching

PACKAGE_DIR = os.path.dirname(os.path.abspath(__file__))


@functools.cache
def package_stamp() -> str:
    """sha256 over the names and contents of the package's Python files."""
    digest = hashlib.sha256()
    for name in sorted(os.listdir(PACKAGE_DIR)):
        if name.endswith(".py"):
            digest.update(name.encode())
            with open(os.path.join(PACKAGE_DIR, name), "rb") as handle:
                digest.update(handle.read())
    return digest.hexdigest()


class _PackageStamp:
    """Mixin: applies to this package's functions only, stamped by the whole package."""

    @classmethod
    def from_function(cls, py_func: Any, py_file: str) -> Any:
        if os.path.dirname(os.path.abspath(py_file)) != PACKAGE_DIR:
            return None
        return super().from_function(py_func, py_file)  # type: ignore[misc]

    def get_source_stamp(self) -> str:
        return package_stamp()


class PackageUserProvidedLocator(_PackageStamp, caching.UserProvidedCacheLocator):
    """`NUMBA_CACHE_DIR`, when set."""


class PackageInTreeLocator(_PackageStamp, caching.InTreeCacheLocator):
    """The package's own `__pycache__`, when writable."""


class PackageUserWideLocator(_PackageStamp, caching.UserWideCacheLocator):
    """The user-wide cache directory (read-only installs)."""


def install() -> None:
    """Put the package locators in front of numba's (idempotent)."""
    classes = caching.CacheImpl._locator_classes
    for cls in (PackageUserWideLocator, PackageInTreeLocator, PackageUserProvidedLocator):
        if cls not in classes:
            classes.insert(0, cls)


install()
