"""`make bench`: run every benchmark script in bench/ and print their tables one after another.

Each script is run in its own process (so peak-memory figures are its own) with its default settings;
``--quick`` is passed through to scripts for a shorter run. A failing benchmark is reported and the
others still run; the exit code is non-zero when any failed.
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

BENCH = Path(__file__).resolve().parent
# Order: cheap, foundational figures first; the end-to-end table last.
ORDER = ["tiling", "simulate", "vpr", "vpr_real", "registration", "vio", "table2"]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="pass --quick to every benchmark")
    ap.add_argument("only", nargs="*", help="run only these benchmarks (names without .py)")
    args = ap.parse_args(argv)
    scripts = [BENCH / f"{n}.py" for n in ORDER if (BENCH / f"{n}.py").exists()]
    scripts += sorted(p for p in BENCH.glob("*.py") if p.stem not in ORDER and p.stem not in ("run_all", "__init__")
                      and not p.stem.startswith("_"))
    if args.only:
        scripts = [p for p in scripts if p.stem in args.only]
    failed: list[str] = []
    summary: list[tuple[str, float, int]] = []
    for script in scripts:
        print(f"\n## bench/{script.name}\n", flush=True)
        t0 = time.perf_counter()
        cmd = [sys.executable, str(script)] + (["--quick"] if args.quick else [])
        rc = subprocess.call(cmd, cwd=BENCH.parent)
        summary.append((script.stem, time.perf_counter() - t0, rc))
        if rc != 0:
            failed.append(script.stem)
    print("\n## summary\n\n| benchmark | wall s | result |\n|---|---:|---|")
    for name, wall, rc in summary:
        print(f"| {name} | {wall:.0f} | {'ok' if rc == 0 else f'FAILED (exit {rc})'} |")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
