"""qnash: quantized distributed Nash equilibrium seeking under DoS attacks, emulated.

The roles live in top-level folders of the repository (players/, jammer/, coordinator/,
traces/) and install as qnash.players, qnash.jammer, qnash.coordinator and qnash.traces
(pyproject's package-dir). Run from a source tree that is not installed (`python -m qnash`
in the repository), they are found beside this folder instead.
"""

import os as _os

_here = _os.path.dirname(__file__)
_root = _os.path.dirname(_here)
if not _os.path.isdir(_os.path.join(_here, "players")) and _os.path.isfile(
        _os.path.join(_root, "players", "__init__.py")):
    # Only these four names: the parent of a source tree is not a place to import from.
    import importlib.machinery as _machinery
    import sys as _sys

    class _Roles:
        """Finds qnash.players & co. in the repository's top-level folders."""

        ROLES = ("players", "jammer", "coordinator", "traces")

        @classmethod
        def find_spec(cls, name, path=None, target=None):
            head, _, role = name.partition(".")
            if head != "qnash" or role not in cls.ROLES:
                return None
            return _machinery.PathFinder.find_spec(name, [_root])

    if not any(f is _Roles or getattr(f, "__name__", "") == "_Roles" for f in _sys.meta_path):
        _sys.meta_path.insert(0, _Roles)  # before an installed qnash's finder: this tree's roles
