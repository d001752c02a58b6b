"""Where a python game's code comes from: a module importable here, or a file named relative
to the config's folder; and the digest of its source, which every process of a run compares
(README "Security": the bus carries the name and the digest, never code)."""

from __future__ import annotations

import hashlib
import importlib
import importlib.util
import sys
from pathlib import Path
from types import ModuleType

from qnash.errors import said

_LOADED: dict[tuple[str, str], ModuleType] = {}  # (file, digest) -> module: each executed once


class ModuleLoadError(ValueError):
    """The module cannot be found or imported: str() is one line (the config says which key)."""


def digest(source: bytes) -> str:
    return "sha256:" + hashlib.sha256(source).hexdigest()


def find(path: str, base: Path) -> Path:
    """base/path; where there is none (the folder another host or a container named: a
    served config, a recording), the same file under the current folder, base's trailing
    folders taken from here, the longest first: /app/configs/../games/g.py is found as
    ./configs/../games/g.py in a checkout. The digest that travels with the config says
    whether it is the same module, so a wrong guess is refused, never run."""
    first = (base / path).resolve()
    if (base.is_dir() and first.exists()) or Path(path).is_absolute():
        return first
    parts = base.parts[1:] if base.is_absolute() else base.parts
    for i in range(len(parts) + 1):
        # only folders that are here: resolve() takes "x/.." away even when x is not
        folder = Path.cwd().joinpath(*parts[i:])
        if folder.is_dir() and (here := (folder / path).resolve()).exists():
            return here
    return first


def load(module: str | None, path: str | None, base: Path,
         elsewhere: bool = False) -> tuple[ModuleType, str, str]:
    """The game's module, its file and the digest of its source. path: relative to base (the
    config file's folder; with elsewhere, a folder another host named: as `find` finds it),
    or absolute; module: imported as Python imports it here."""
    if path is not None:
        file = find(path, base) if elsewhere else (base / path).resolve()
        try:
            source = file.read_bytes()
        except OSError as e:
            raise ModuleLoadError(f"cannot read {file} ({e.strerror}; relative to {base})") from None
        d = digest(source)
        mod = _LOADED.get((str(file), d))
        if mod is None:
            name = f"qnash_game_{d[7:23]}"
            spec = importlib.util.spec_from_file_location(name, file)
            if spec is None or spec.loader is None:
                raise ModuleLoadError(f"{file} is not a Python module")
            mod = importlib.util.module_from_spec(spec)
            sys.modules[name] = mod  # dataclasses and pickling look modules up by name
            try:
                spec.loader.exec_module(mod)
            except Exception as e:
                del sys.modules[name]
                raise ModuleLoadError(f"importing {file} raised {type(e).__name__}: "
                                      f"{said(e)}") from None
            _LOADED[(str(file), d)] = mod
        return mod, str(file), d
    assert module is not None
    try:
        mod = importlib.import_module(module)
    except Exception as e:
        raise ModuleLoadError(f"cannot import {module!r} ({type(e).__name__}: {said(e)})") from None
    src = getattr(mod, "__file__", None)
    if src is None:
        raise ModuleLoadError(f"{module!r} has no source file to take a digest of")
    try:
        return mod, src, digest(Path(src).read_bytes())
    except OSError as e:
        raise ModuleLoadError(f"cannot read {src} ({e.strerror})") from None
