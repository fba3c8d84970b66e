"""`sim_autopilot.jit_cache`: numba's on-disk cache follows a constant edited in another file.

Worked case: a package whose compiled function returns a constant imported from a second
module. Four processes share one cache directory: the first compiles, the second loads, then
the constant's module is edited (the compiled function's own file is not), and the third
must return the new value; the fourth loads it again. A twin without `keep_fresh` shows what
numba does by itself: it keeps returning the old value.
"""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from sim_autopilot import jit_cache

ROOT = Path(__file__).resolve().parents[1]

_KERNEL = """
import numba
from sim_autopilot.jit_cache import keep_fresh
from .consts import K

@numba.njit(cache=True)
def f():
    return K
{tail}
"""


def _package(base: Path) -> Path:
    pkg = base / "jcpkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    (pkg / "consts.py").write_text("K = 2.0\n")
    (pkg / "kern.py").write_text(
        _KERNEL.format(tail='FLUSHED = keep_fresh(globals(), packages=("jcpkg",))')
    )
    (pkg / "plain.py").write_text(_KERNEL.format(tail=""))
    return pkg


def _probe(base: Path) -> str:
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_DISABLE_JIT"}
    env["PYTHONPATH"] = os.pathsep.join([str(base), str(ROOT)])
    env["NUMBA_CACHE_DIR"] = str(base / "numba-cache")
    code = "from jcpkg import kern, plain; print(kern.f(), plain.f(), kern.FLUSHED)"
    done = subprocess.run(
        [sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    return done.stdout.strip()


def test_a_constant_edited_in_another_module_reaches_the_cached_kernel(tmp_path: Path) -> None:
    pkg = _package(tmp_path)
    assert _probe(tmp_path) == "2.0 2.0 True"  # first compile: no stamp yet
    assert _probe(tmp_path) == "2.0 2.0 False"  # loaded from the cache, nothing emptied
    (pkg / "consts.py").write_text("K = 3.0\n")
    assert _probe(tmp_path) == "3.0 2.0 True"  # numba alone keeps 2.0
    assert _probe(tmp_path) == "3.0 2.0 False"
    assert [p.name for p in (tmp_path / "numba-cache").rglob("kern.sources")] == ["kern.sources"]


def test_the_sources_of_a_kernel_are_its_imports_followed_through(tmp_path: Path) -> None:
    pkg = _package(tmp_path)
    (pkg / "deep.py").write_text("from .kern import f\n")
    sys.path.insert(0, str(tmp_path))
    try:
        names = [p.name for p in jit_cache.sources("jcpkg.deep", ("jcpkg",))]
    finally:
        sys.path.remove(str(tmp_path))
        for name in [m for m in sys.modules if m == "jcpkg" or m.startswith("jcpkg.")]:
            del sys.modules[name]
    # deep -> kern -> consts; numba and sim_autopilot are not of the package
    assert names == ["consts.py", "deep.py", "kern.py"]
    # the simulator's kernels: the companion's constants and the aircraft model count
    follow = {p.name for p in jit_cache.sources("sim_autopilot.swarm.follow_kernel")}
    assert {"control.py", "kinematics.py", "reference.py", "follow_kernel.py"} <= follow
    autopilot = {p.name for p in jit_cache.sources("sim_autopilot.autopilot")}
    assert {"dynamics.py", "aerosonde.py", "rotation.py", "autopilot.py"} <= autopilot
