"""A slim board installs ``foundloc`` without its extras: every runtime module imports without matplotlib
(extra ``plot``) and rosbags (extra ``bags``), and the commands that need them say which extra to install."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

SCRIPT = r"""
import importlib, importlib.abc, pkgutil, sys
BLOCKED = {"matplotlib", "rosbags", "rasterio", "dask", "distributed", "mapbuild"}

class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ModuleNotFoundError(f"blocked for this test: {name}")
        return None

sys.meta_path.insert(0, Block())
import runtime
from runtime.extras import MissingExtraError
NEEDS_EXTRA = {"runtime.eval.plots": "foundloc[plot]"}
failed = []
names = ["runtime.cli"] + [m.name for m in pkgutil.walk_packages(runtime.__path__, "runtime.")]
for name in names:
    try:
        importlib.import_module(name)
        if name in NEEDS_EXTRA:
            failed.append(f"{name}: imported without its extra")
    except MissingExtraError as exc:
        if NEEDS_EXTRA.get(name, "?") not in str(exc):
            failed.append(f"{name}: {exc}")
    except Exception as exc:
        failed.append(f"{name}: {type(exc).__name__}: {exc}")
from runtime.sources.bag import BagSource, BagTopics
try:
    BagSource(sys.argv[1], BagTopics(image="/cam/image_raw", imu="/imu"))
    failed.append("BagSource opened without rosbags")
except MissingExtraError as exc:
    if "foundloc[bags]" not in str(exc):
        failed.append(f"BagSource: {exc}")
print("\n".join(failed) if failed else "ok")
sys.exit(1 if failed else 0)
"""


def test_runtime_imports_without_extras_and_names_the_missing_one(tmp_path: Path) -> None:
    res = subprocess.run([sys.executable, "-c", SCRIPT, str(tmp_path / "flight.bag")], cwd=REPO,
                         capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stdout + res.stderr[-3000:]
    assert res.stdout.strip().endswith("ok")


def test_foundloc_eval_without_plot_extra_fails_at_once_naming_it(tmp_path: Path) -> None:
    """``foundloc eval`` on a board without matplotlib: exit 2 before any work, the extra and ``--no-plots``
    named in one line."""
    script = (
        "import importlib.abc, sys\n"
        "class B(importlib.abc.MetaPathFinder):\n"
        "    def find_spec(self, name, path=None, target=None):\n"
        "        if name.split('.')[0] == 'matplotlib': raise ModuleNotFoundError(name)\n"
        "sys.meta_path.insert(0, B())\n"
        "from runtime.cli import main\n"
        "sys.argv = ['foundloc', 'eval', sys.argv[1]]\n"
        "main()\n"
    )
    res = subprocess.run([sys.executable, "-c", script, str(tmp_path)], cwd=REPO, capture_output=True, text=True,
                         timeout=120)
    assert res.returncode == 2, res.stderr[-2000:]
    assert "foundloc[plot]" in res.stderr and "--no-plots" in res.stderr and "Traceback" not in res.stderr
