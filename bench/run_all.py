"""`make bench`: run every benchmark script in bench/, print their tables and write them to docs/benchmarks.md.

Each script is run in its own process (so peak-memory figures are its own) with its default settings;
``--quick`` is passed through for a shorter run. A failing benchmark is reported and the others still run;
the exit code is non-zero when any failed.

docs/benchmarks.md gets one section per benchmark: the exact command, what the script measures (its
docstring's first paragraph), the machine it ran on and the tables it printed. Running a subset
(``python bench/run_all.py vpr vio``) replaces only those sections and keeps the others.
"""

from __future__ import annotations

import argparse
import os
import platform
import re
import subprocess
import sys
import time
from pathlib import Path

BENCH = Path(__file__).resolve().parent
REPO = BENCH.parent
DOC = REPO / "docs" / "benchmarks.md"
# Order: cheap, foundational figures first; the end-to-end table last.
ORDER = ["tiling", "simulate", "vpr", "vpr_real", "registration", "vio", "table2", "integrity", "strip", "table1"]
HEADER = """# Benchmarks

Written by `make bench` (`python bench/run_all.py`): do not edit by hand. Each section is one script's own
output, with the command that produced it and the machine it ran on. Wall-clock figures on a shared machine
are noisy: compare numbers from the same section only. Design notes (`docs/design/`) say which of these
numbers chose which default, and on what data.
"""
_SECTION = re.compile(r"^## `(python bench/[^`]+)`$", re.M)


def scripts(only: list[str]) -> list[Path]:
    found = [BENCH / f"{n}.py" for n in ORDER if (BENCH / f"{n}.py").exists()]
    found += sorted(p for p in BENCH.glob("*.py") if p.stem not in ORDER and p.stem not in ("run_all", "__init__")
                    and not p.stem.startswith("_"))
    return [p for p in found if p.stem in only] if only else found


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    load = " ".join(f"{x:.1f}" for x in os.getloadavg()) if hasattr(os, "getloadavg") else "n/a"
    return f"{cpu}, {cores} cores available, load average {load} at the start, Python {platform.python_version()}"


def purpose(script: Path) -> str:
    import ast

    doc = ast.get_docstring(ast.parse(script.read_text())) or ""
    return " ".join(doc.split("\n\n")[0].split())


def run_one(script: Path, quick: bool) -> tuple[str, str, int, float]:
    """(command, captured stdout, exit code, wall seconds); stdout is echoed as it comes."""
    cmd = [sys.executable, str(script.relative_to(REPO))] + (["--quick"] if quick else [])
    shown = "python " + " ".join(cmd[1:])
    t0 = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=subprocess.PIPE, text=True)
    assert proc.stdout is not None
    lines = []
    for line in proc.stdout:
        sys.stdout.write(line)
        sys.stdout.flush()
        lines.append(line)
    rc = proc.wait()
    return shown, "".join(lines), rc, time.perf_counter() - t0


def section(script: Path, command: str, out: str, rc: int, wall: float, where: str) -> str:
    result = "ok" if rc == 0 else f"FAILED (exit {rc})"
    body = out.strip() or "(no output)"
    if not any(line.startswith("|") for line in body.splitlines()):  # fixed-width text, not markdown tables
        body = f"```text\n{body}\n```"
    return (f"## `{command}`\n\n{purpose(script)}\n\n- machine: {where}\n- result: {result}, {wall:.0f} s wall\n\n"
            f"{body}\n")


def merge(old: str, new: dict[str, str], every: list[Path] | None = None) -> str:
    """The document with the sections in ``new`` (keyed by command) replaced or added, others kept; the
    scripts of ``every`` with no section yet are listed at the end."""
    kept: dict[str, str] = {}
    parts = _SECTION.split(old.split("\n## Not run yet\n")[0])
    for i in range(1, len(parts) - 1, 2):
        kept[parts[i]] = f"## `{parts[i]}`{parts[i + 1]}".rstrip() + "\n"
    # a rerun with or without --quick replaces the other variant of the same script
    for cmd in new:
        base = cmd.replace(" --quick", "")
        for k in [k for k in kept if k.replace(" --quick", "") == base]:
            del kept[k]
    kept.update(new)
    doc = HEADER + "\n" + "\n".join(kept[k] for k in kept)
    ran = {k.split()[1] for k in kept}  # "bench/NAME.py"
    todo = [p for p in every or [] if f"bench/{p.name}" not in ran]
    if todo:
        doc += "\n## Not run yet\n\n" + "".join(f"- `python bench/{p.name}`\n" for p in todo)
    return doc


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--quick", action="store_true", help="pass --quick to every benchmark")
    ap.add_argument("--no-doc", action="store_true", help="print only; leave docs/benchmarks.md as it is")
    ap.add_argument("only", nargs="*", help="run only these benchmarks (names without .py)")
    args = ap.parse_args(argv)
    where = machine()
    done: dict[str, str] = {}
    summary: list[tuple[str, float, int]] = []
    for script in scripts(args.only):
        print(f"\n## bench/{script.name}\n", flush=True)
        command, out, rc, wall = run_one(script, args.quick)
        summary.append((script.stem, wall, rc))
        done[command] = section(script, command, out, rc, wall, where)
        if not args.no_doc:  # after every script, so an interrupted run keeps what it measured
            DOC.write_text(merge(DOC.read_text() if DOC.exists() else "", done, scripts([])))
    print("\n## summary\n\n| benchmark | wall s | result |\n|---|---:|---|")
    for name, wall, rc in summary:
        print(f"| {name} | {wall:.0f} | {'ok' if rc == 0 else f'FAILED (exit {rc})'} |")
    if not args.no_doc:
        print(f"\nwrote {DOC.relative_to(REPO)}")
    return 1 if any(rc != 0 for _, _, rc in summary) else 0


if __name__ == "__main__":
    sys.exit(main())
