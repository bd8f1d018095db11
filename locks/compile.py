"""Refresh the install locks (``make lock``): resolve the project's requirements afresh and pin every package.

``dev.txt``      the ground station, plotting, bag replay and the test tools: what ``make setup`` installs.
``runtime.txt``  the onboard runtime alone (``pip install foundloc`` on a board), resolved under the
                 constraint of ``dev.txt`` so that both locks agree on every package they share.

pip resolves without installing (``--dry-run --report``), from the same indexes ``make setup`` uses.
torch is pinned to 2.13.0, the CPU build on the build machines' disk; any other torch spec pulls CUDA.
"""

from __future__ import annotations

import json
import platform
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
TORCH = "torch==2.13.0"
SETS = {
    "dev.txt": (".[mapbuild,plot,bags,dev]", None),
    "runtime.txt": (".", "dev.txt"),
}


def resolve(target: str, constraint: Path | None) -> dict[str, str]:
    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "report.json"
        cmd = [sys.executable, "-m", "pip", "install", "--quiet", "--dry-run", "--ignore-installed",
               "--report", str(report), TORCH, target]
        if constraint is not None:
            cmd += ["-c", str(constraint)]
        subprocess.run(cmd, cwd=ROOT, check=True)
        items = json.loads(report.read_text())["install"]
    pins = {}
    for it in items:
        name, version = it["metadata"]["name"], it["metadata"]["version"]
        if name.lower() == "foundloc":
            continue
        # The CPU build's local label (+cpu) stays out: ``torch==2.13.0`` matches it where it is on disk.
        pins[name] = TORCH.split("==")[1] if name.lower() == "torch" else version
    return pins


def write(path: Path, target: str, pins: dict[str, str]) -> None:
    head = [
        f"# Pinned install of `{target}` (torch first: make setup installs it before the rest).",
        f"# Resolved for CPython {platform.python_version_tuple()[0]}.{platform.python_version_tuple()[1]}"
        f" on {platform.system().lower()} {platform.machine()}. Refresh with `make lock`; do not edit by hand.",
        f"{TORCH}",
    ]
    body = [f"{n}=={v}" for n, v in sorted(pins.items(), key=lambda kv: kv[0].lower()) if n.lower() != "torch"]
    path.write_text("\n".join(head + body) + "\n")
    print(f"{path.name}: {len(pins)} packages")


def main() -> None:
    for name, (target, constraint) in SETS.items():
        pins = resolve(target, HERE / constraint if constraint else None)
        write(HERE / name, target, pins)


if __name__ == "__main__":
    main()
