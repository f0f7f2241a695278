"""freecap_core never imports the bus, the web stack or the wire codec.

Runs in a fresh interpreter with a ``sys.meta_path`` finder whose ``find_spec`` refuses the
forbidden top-level packages (``find_spec`` is what Python 3.4+ calls; a ``find_module``-only
blocker is silently ignored since 3.12), imports every module of the package, and first
checks that the blocker really blocks an installed package.
"""

from __future__ import annotations

import importlib.util
import subprocess
import sys
import textwrap
from pathlib import Path

BLOCKED = ("zenoh", "fastapi", "uvicorn", "msgpack", "starlette")
ROOT = Path(__file__).resolve().parents[2]

SCRIPT = textwrap.dedent(
    """
    import importlib, importlib.abc, pkgutil, sys
    BLOCKED = set(sys.argv[1].split(","))

    class Blocker(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path=None, target=None):
            if name.split(".")[0] in BLOCKED:
                raise ModuleNotFoundError(f"blocked by the import-boundary test: {name}", name=name)
            return None

    sys.meta_path.insert(0, Blocker())
    assert not BLOCKED & set(sys.modules), "imported before the blocker"

    # the blocker must really block (zenoh is installed in this environment)
    try:
        import zenoh  # noqa: F401
    except ModuleNotFoundError as exc:
        assert "blocked by the import-boundary test" in str(exc), exc
    else:
        raise SystemExit("BLOCKER DOES NOT BLOCK")

    import freecap_core
    names = ["freecap_core"]
    for info in pkgutil.walk_packages(freecap_core.__path__, "freecap_core."):
        names.append(info.name)
    for name in names:
        importlib.import_module(name)  # a forbidden import raises ModuleNotFoundError here
    leaked = sorted(BLOCKED & {m.split(".")[0] for m in sys.modules})
    assert not leaked, leaked
    print("IMPORTED", len(names), " ".join(names))
    """
)


def test_blocked_packages_are_installed():
    # otherwise the blocker check below would prove nothing
    assert importlib.util.find_spec("zenoh") is not None
    assert importlib.util.find_spec("msgpack") is not None


def test_freecap_core_imports_without_bus_or_web_stack():
    res = subprocess.run(
        [sys.executable, "-c", SCRIPT, ",".join(BLOCKED)], cwd=ROOT, capture_output=True, text=True, timeout=240,
    )
    assert res.returncode == 0, f"stdout:\n{res.stdout}\nstderr:\n{res.stderr}"
    line = next(ln for ln in res.stdout.splitlines() if ln.startswith("IMPORTED"))
    names = line.split()[2:]
    # the walk really covered the package: the foundation modules are among them
    for mod in ("kinematics", "skeleton", "camera", "frames", "errors", "metrics"):
        assert f"freecap_core.{mod}" in names


def test_the_blocker_catches_a_forbidden_import(tmp_path):
    """A throwaway package that imports msgpack fails under the same blocker."""
    pkg = tmp_path / "badpkg"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("import msgpack\n")
    script = SCRIPT.replace("import freecap_core", "import badpkg as freecap_core").replace(
        '"freecap_core."', '"badpkg."').replace('names = ["freecap_core"]', 'names = ["badpkg"]')
    res = subprocess.run(
        [sys.executable, "-c", script, ",".join(BLOCKED)], cwd=tmp_path, capture_output=True, text=True, timeout=120,
    )
    assert res.returncode != 0
    assert "blocked by the import-boundary test: msgpack" in res.stderr
