"""Numba's on-disk cache for the compiled kernels, keyed by the source of the whole package.

Numba checks only the file of a cached function; the kernels call functions of the other files of
this package (inlined into the cached code), so an edit there would leave a stale cache. The
locators below give every function of this package one stamp, the hash of all its `.py` files.

They also file the cache under that stamp rather than under where the package lies: one folder,
`marl_ros_fast_<stamp>`, in `NUMBA_CACHE_DIR` if set, else in the user-wide cache directory
(numba's, `~/.cache/numba` on Linux), else (no writable user cache) in the package's own
`__pycache__`. So every copy of the same sources shares one compile: the venv's package, a
`colcon build` install of it, a second clone. Numba's own locators file by the source folder's
path, so a fresh `colcon build` made its learner compile the kernels again (about a minute of
CPU in the background) after `marl-ros compile` had filled the cache. What the cache holds
refers to the functions by module name (`marl_ros.core.fast.loop`), never by path, and numba
keys each entry by the CPU and numba's version too. Each version of the sources leaves its
folder (about 11 MB); an old one can be deleted at any time. The locators must be installed
before the first `njit(cache=True)` of the package runs: every kernel module imports this one
first.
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


def cache_folder_name() -> str:
    """The folder every copy of these sources caches in (inside the cache directory)."""
    return f"marl_ros_fast_{package_stamp()[:24]}"


class _PackageStamp:
    """Mixin: applies to this package's functions only, stamped by the whole package."""

    @classmethod
    def from_function(cls, py_func: Any, py_file: str) -> Any:
        if os.path.dirname(os.path.abspath(py_file)) != PACKAGE_DIR:
            return None
        return super().from_function(py_func, py_file)  # type: ignore[misc]

    def get_source_stamp(self) -> str:
        return package_stamp()


class _ByStamp(_PackageStamp):
    """Mixin: the cache folder named by the stamp, not by the path of the sources."""

    @classmethod
    def get_suitable_cache_subpath(cls, py_file: str) -> str:
        return cache_folder_name()


class PackageUserProvidedLocator(_ByStamp, caching.UserProvidedCacheLocator):
    """`NUMBA_CACHE_DIR`, when set."""


class PackageUserWideLocator(_ByStamp, caching.UserWideCacheLocator):
    """The user-wide cache directory, when writable."""


class PackageInTreeLocator(_PackageStamp, caching.InTreeCacheLocator):
    """The package's own `__pycache__` (no writable user cache directory)."""


LOCATORS = (PackageUserProvidedLocator, PackageUserWideLocator, PackageInTreeLocator)


def cache_path() -> str | None:
    """Where this process caches the kernels (the first locator that can), None if nowhere."""
    source = os.path.join(PACKAGE_DIR, "loop.py")
    for cls in LOCATORS:
        locator = cls.from_function(cache_path, source)
        if locator is not None:
            return locator.get_cache_path()
    return None


def install() -> None:
    """Put the package locators, in the order of LOCATORS, in front of numba's (idempotent)."""
    classes = caching.CacheImpl._locator_classes
    for cls in reversed(LOCATORS):
        if cls not in classes:
            classes.insert(0, cls)


install()
