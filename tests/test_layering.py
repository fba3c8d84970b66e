"""The package boundaries, enforced: what the companion may import, and what its pure core may not.

1. `swarm_companion` (the daemon and the ground station, what a companion computer installs)
   imports only the standard library, itself and the distributions `pyproject.toml` lists as
   base dependencies: never `sim_autopilot`, numba, scipy, jsbsim, matplotlib or tqdm.
2. Its pure core (frames, kinematics, state, formation, hierarchy, guidance, laws, control,
   the decision core, the mode vocabulary and the clock estimate) imports no sockets, threads,
   processes, Zenoh, pymavlink or serial ports, directly or through another module.
3. Every module of `swarm_companion` imports, and ``swarm-companion --help`` and
   ``swarm-gcs --help`` run, in an interpreter where the simulator's packages cannot be
   imported at all.
4. The base dependencies, followed through the installed distributions' own requirements, pull
   in none of the simulator's packages.
"""

from __future__ import annotations

import ast
import importlib.metadata as md
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from blocked_imports import run_blocked

ROOT = Path(__file__).resolve().parent.parent
PACKAGE = ROOT / "swarm_companion"
SIM_ONLY = {"sim_autopilot", "numba", "scipy", "jsbsim", "matplotlib", "tqdm", "llvmlite"}
PURE_CORE = {
    "frames",
    "kinematics",
    "state",
    "formation",
    "hierarchy",
    "guidance",
    "guard",
    "reference",
    "guidance_config",
    "laws",
    "control",
    "companion",
    "modes",
    "clock",
}
NO_IO_IN_CORE = {
    "socket",
    "select",
    "selectors",
    "threading",
    "_thread",
    "asyncio",
    "subprocess",
    "multiprocessing",
    "concurrent",
    "signal",
    "zenoh",
    "pymavlink",
    "serial",
    "time",
}


def _module_name(path: Path, root: Path = ROOT) -> str:
    rel = path.relative_to(root).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def _imports(path: Path, root: Path = ROOT) -> set[str]:
    """Absolute names of every module `path` imports (relative imports resolved)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    here = _module_name(path, root).split(".")
    package = here if path.name == "__init__.py" else here[:-1]
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                mod = ".".join([*base, node.module] if node.module else base)
            else:
                mod = node.module or ""
            out.add(mod)
            # "from package import module" imports that module too
            out.update(f"{mod}.{alias.name}" for alias in node.names)
    return out


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for p in sorted(PACKAGE.rglob("*.py"))}


def _top(name: str) -> str:
    return name.split(".")[0]


def _base_distributions() -> set[str]:
    doc = tomllib.loads((ROOT / "pyproject.toml").read_text())
    return {_dist_name(r) for r in doc["project"]["dependencies"]}


def _dist_name(requirement: str) -> str:
    m = re.match(r"\s*([A-Za-z0-9][A-Za-z0-9._-]*)", requirement)
    assert m is not None, requirement
    return re.sub(r"[-_.]+", "-", m.group(1)).lower()


def _foreign_imports(modules: dict[str, Path], root: Path = ROOT) -> list[str]:
    """Each import of these modules that is not the stdlib, the package or a base dependency."""
    allowed = _base_distributions()
    by_import = md.packages_distributions()
    problems = []
    for mod, path in modules.items():
        for name in sorted(_imports(path, root)):
            top = _top(name)
            if top in SIM_ONLY:
                problems.append(f"{mod} imports {name} (simulator only)")
            elif top in sys.stdlib_module_names or top in ("__future__", "swarm_companion"):
                continue
            else:
                dists = {_dist_name(d) for d in by_import.get(top, [])}
                if not dists & allowed:
                    problems.append(f"{mod} imports {name}, from {dists or 'no distribution'}")
    return problems


def test_the_companion_imports_only_the_stdlib_itself_and_its_base_dependencies() -> None:
    assert _foreign_imports(_modules()) == []


def test_the_import_check_fires_on_simulator_and_undeclared_imports(tmp_path: Path) -> None:
    bad = tmp_path / "swarm_companion" / "oops.py"
    bad.parent.mkdir()
    bad.write_text(
        "from sim_autopilot.geo import x\nfrom . import frames\nimport numba.core\n"
        "import hypothesis\nimport numpy, os\n"
    )
    assert _imports(bad, tmp_path) >= {"sim_autopilot.geo", "numba.core", "swarm_companion.frames"}
    assert _foreign_imports({"swarm_companion.oops": bad}, tmp_path) == [
        "swarm_companion.oops imports hypothesis, from {'hypothesis'}",
        "swarm_companion.oops imports numba.core (simulator only)",
        "swarm_companion.oops imports sim_autopilot.geo (simulator only)",
        "swarm_companion.oops imports sim_autopilot.geo.x (simulator only)",
    ]


def _core_problems(modules: dict[str, Path], core: set[str], root: Path = ROOT) -> list[str]:
    """Each import of a core module that does I/O, or that leaves the core."""
    problems = []
    for mod in sorted(core):
        for name in sorted(_imports(modules[mod], root)):
            if _top(name) in NO_IO_IN_CORE:
                problems.append(f"{mod} imports {name}")
            elif _top(name) == "swarm_companion" and name in modules and name not in core:
                problems.append(f"{mod} imports {name}, which is not in the pure core")
    return problems


def test_the_pure_core_reaches_no_socket_thread_zenoh_or_mavlink() -> None:
    modules = _modules()
    core = {f"swarm_companion.{m}" for m in PURE_CORE}
    assert core <= set(modules), sorted(core - set(modules))
    assert _core_problems(modules, core) == []


def test_the_core_check_fires_on_io_and_on_a_way_out_of_the_core(tmp_path: Path) -> None:
    pkg = tmp_path / "swarm_companion"
    pkg.mkdir()
    (pkg / "guidance.py").write_text("import threading\nfrom swarm_companion import link\n")
    (pkg / "link.py").write_text("import socket\n")
    modules = {_module_name(f, tmp_path): f for f in pkg.glob("*.py")}
    assert _core_problems(modules, {"swarm_companion.guidance"}, tmp_path) == [
        "swarm_companion.guidance imports swarm_companion.link, which is not in the pure core",
        "swarm_companion.guidance imports threading",
    ]


def _run_blocked(code: str) -> subprocess.CompletedProcess[str]:
    return run_blocked(code, SIM_ONLY)


def test_every_companion_module_imports_without_the_simulators_packages() -> None:
    names = sorted(m for m in _modules() if not m.endswith("__main__"))
    code = f"import importlib\nfor n in {names!r}:\n    importlib.import_module(n)\nprint(len({names!r}))\n"
    r = _run_blocked(code)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == str(len(names))


@pytest.mark.parametrize(
    ("module", "prog"),
    [("swarm_companion.cli", "swarm-companion"), ("swarm_companion.gcs.cli", "swarm-gcs")],
)
def test_help_runs_without_the_simulators_packages(module: str, prog: str) -> None:
    r = _run_blocked(f"import sys\nfrom {module} import main\nsys.exit(main(['--help']))\n")
    assert r.returncode == 0, r.stderr
    assert f"usage: {prog}" in r.stdout


def test_the_blocker_really_blocks() -> None:
    r = _run_blocked("import scipy\n")
    assert r.returncode != 0
    assert "blocked for this test: scipy" in r.stderr


def _requirement_closure(roots: set[str]) -> set[str]:
    seen: set[str] = set()
    todo = list(roots)
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        try:
            reqs = md.requires(name) or []
        except md.PackageNotFoundError:
            continue
        for r in reqs:
            if "extra ==" in r:  # an optional extra of that distribution
                continue
            todo.append(_dist_name(r))
    return seen


def test_the_base_dependencies_pull_in_no_simulator_package() -> None:
    closure = _requirement_closure(_base_distributions())
    assert "pymavlink" in closure and "lxml" in closure  # pymavlink's own requirements followed
    assert closure.isdisjoint({"numba", "scipy", "jsbsim", "matplotlib", "tqdm", "llvmlite"})
