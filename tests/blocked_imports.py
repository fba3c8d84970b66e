"""Run Python code in a child interpreter in which some top-level packages cannot be imported.

How a test shows what happens on a machine without an extra installed, without a second venv.
"""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterable
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

_BLOCKER = """
import importlib.abc, sys
BLOCKED = {blocked!r}
class Blocker(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"blocked for this test: {{name}}")
        return None
sys.meta_path.insert(0, Blocker())
import importlib.util
_find_spec = importlib.util.find_spec
def find_spec(name, package=None):
    if name.split(".")[0] in BLOCKED:
        return None
    return _find_spec(name, package)
importlib.util.find_spec = find_spec
"""


def run_blocked(
    code: str, blocked: Iterable[str], cwd: Path = ROOT, timeout_s: float = 120.0
) -> subprocess.CompletedProcess[str]:
    """Run ``code`` with ``blocked`` packages unimportable (and unfound by find_spec)."""
    script = _BLOCKER.format(blocked=sorted(blocked)) + code
    return subprocess.run(
        [sys.executable, "-c", script], cwd=cwd, capture_output=True, text=True, timeout=timeout_s
    )
