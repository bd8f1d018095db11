"""Shared pieces of the reliability tests (``tests/test_reliability_*.py``): a small real world (generated
orthophoto GeoTIFF -> map pack -> short simulated flight) and the one-line-error assertion."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

WORLD_CACHE: dict[str, dict[str, Path]] = {}


def build_world(d: Path) -> dict[str, Path]:
    """A 400 m generated orthophoto, its pack (weights-free quick preset) and an 8 s flight over it."""
    from mapbuild.build import run as build
    from mapbuild.simulate import Pattern
    from mapbuild.simulate import run as simulate
    from mapbuild.synthmap import SynthMapConf
    from mapbuild.synthmap import run as synth

    d.mkdir(parents=True, exist_ok=True)
    ortho = synth(SynthMapConf(size_m=400.0, seed=3), d / "map.tif")
    pack = build([ortho], d / "map.fpack", tile_preset="quick", quiet=True)
    flight = simulate({"trajectory": {"pattern": Pattern.EIGHT, "altitude_m": 60.0, "speed_mps": 6.0,
                                      "duration_s": 8.0, "length_m": 200.0},
                       "camera": {"rate_hz": 10.0, "width": 160, "height": 128}, "seed": 4}, ortho, d / "flight")
    return {"dir": d, "ortho": Path(ortho), "pack": Path(pack), "flight": Path(flight)}


def copy(src: Path, dst: Path) -> Path:
    if dst.exists():
        shutil.rmtree(dst)
    shutil.copytree(src, dst, symlinks=True)
    return dst


def assert_clean_error(result: Any, *needles: str) -> str:
    """Exit 2, exactly one line on stderr starting with ``error:`` and naming every needle, no traceback."""
    assert result.exit_code == 2, (result.exit_code, result.output, result.exception)
    msg = result.stderr.strip()
    assert msg.count("\n") == 0 and msg.startswith("error: "), msg
    for n in needles:
        assert n in msg, (n, msg)
    assert "Traceback" not in result.output
    return msg
