"""numba's on-disk caches kept in step with every source file a compiled function is built from.

The simulator's kernels are compiled with ``cache=True``: numba writes the machine code next to
the module (``__pycache__``, or ``NUMBA_CACHE_DIR``) and loads it in the next process unless
*that module's* file has changed. It does not look further. A constant imported from another
module (``swarm_companion.control.TRIM_THROTTLE_TABLE``) is frozen into the code as it was at
compile time, and a compiled function of another module (``dynamics.derivatives``) is compiled
into its callers. Edit either, and the next run flies the old one, with nothing to say so
(numba's notes on caching list both among its limits).

`keep_fresh`, called at the end of each module that compiles with ``cache=True``, closes that
gap. It hashes the bytes of every source file the module imports from this project,
transitively (read from the top-level ``import`` statements, so a plain constant counts as
well as a function), and keeps the hash in a ``<module>.sources`` file beside numba's. When
the hash differs, it empties the cache index of every compiled function of the module, and
numba compiles them afresh on their first call (about half a minute for the whole simulator
on two cores, once after such an edit).
"""

from __future__ import annotations

import functools
import hashlib
import importlib.util
import os
import re
import sys
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

PACKAGES = ("sim_autopilot", "swarm_companion")
"""The packages whose sources count: this project's."""


def _ours(name: str, packages: Iterable[str]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in packages)


def _origin(name: str) -> Path | None:
    """The source file of module ``name`` (None: not a module, or no file)."""
    module = sys.modules.get(name)
    file = getattr(module, "__file__", None)
    if file is None:
        try:
            spec = importlib.util.find_spec(name)
        except (ImportError, ValueError):
            return None
        file = None if spec is None else spec.origin
    return Path(file) if file and file.endswith(".py") else None


_FROM = re.compile(r"^from[ \t]+(\.*[\w.]*)[ \t]+import[ \t]+(\([^)]*\)|[^\n]*)", re.MULTILINE)
_IMPORT = re.compile(r"^import[ \t]+([^\n]*)", re.MULTILINE)


def _names(text: str) -> list[str]:
    """The imported names of an import list (``a as b, c``, parenthesised, comments)."""
    text = re.sub(r"#[^\n]*", "", text).strip("() \t\n")
    return [part.split()[0] for part in text.split(",") if part.strip()]


@functools.cache  # the modules share most of their sources: each file is read once
def _imported(name: str, path: Path, packages: tuple[str, ...]) -> frozenset[str]:
    """The modules of ``packages`` that the source ``path`` of module ``name`` imports at its
    top level (the imports a compiled function can use: it cannot import itself)."""
    text = path.read_text(encoding="utf-8")
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: set[str] = set()
    for match in _IMPORT.finditer(text):
        found.update(_names(match.group(1)))
    for match in _FROM.finditer(text):
        base = importlib.util.resolve_name(match.group(1), package)
        found.add(base)
        # ``from . import follow_kernel`` names a module; ``from .x import K`` a value
        found.update(f"{base}.{alias}" for alias in _names(match.group(2)))
    return frozenset(m for m in found if _ours(m, packages) and _origin(m) is not None)


def sources(name: str, packages: Iterable[str] = PACKAGES) -> list[Path]:
    """Module ``name``'s source file and those of every module of ``packages`` it imports,
    directly or through others, sorted."""
    packages = tuple(packages)
    seen: dict[str, Path] = {}
    todo = [name]
    while todo:
        current = todo.pop()
        if current in seen:
            continue
        path = _origin(current)
        if path is None:
            continue
        seen[current] = path
        todo.extend(_imported(current, path, packages) - seen.keys())
    return sorted(set(seen.values()))


def fingerprint(name: str, packages: Iterable[str] = PACKAGES) -> str:
    """SHA-256 over the sources of `sources` (each file's name and bytes)."""
    digest = hashlib.sha256()
    for path in sources(name, packages):
        data = path.read_bytes()
        digest.update(f"{path.name}\0{len(data)}\0".encode())
        digest.update(data)
    return digest.hexdigest()


def keep_fresh(namespace: Mapping[str, Any], packages: Iterable[str] = PACKAGES) -> bool:
    """Empty the on-disk caches of the compiled functions defined in the module whose globals
    are ``namespace`` if any source they are built from changed since they were written.

    Returns whether it emptied them. Does nothing where numba does not cache (no compiled
    function with a cache, or a cache directory that cannot be written).
    """
    name = namespace["__name__"]
    caches: list[Any] = []
    for value in namespace.values():
        py_func = getattr(value, "py_func", None)
        cache: Any = getattr(value, "_cache", None)
        if py_func is None or getattr(py_func, "__module__", None) != name:
            continue
        if getattr(cache, "_cache_path", None) is not None and hasattr(cache, "flush"):
            caches.append(cache)
    if not caches:
        return False
    stamp = Path(caches[0]._cache_path) / f"{name.rpartition('.')[2]}.sources"
    now = fingerprint(name, packages)
    try:
        if stamp.read_text() == now:
            return False
    except OSError:
        pass
    for cache in caches:
        cache.flush()
    tmp = stamp.with_name(f"{stamp.name}.{os.getpid()}.tmp")
    try:
        stamp.parent.mkdir(parents=True, exist_ok=True)
        tmp.write_text(now)
        os.replace(tmp, stamp)
    except OSError:  # a read-only install: numba cannot save there either
        tmp.unlink(missing_ok=True)
    return True
