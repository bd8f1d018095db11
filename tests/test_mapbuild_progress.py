"""Progress of long ground-station stages where stderr is not a terminal (a log file, CI)."""

from __future__ import annotations

import re

import pytest

from mapbuild.progress import progress_bar


def test_a_log_gets_lines_with_the_count_the_rate_and_an_eta(capsys: pytest.CaptureFixture[str]) -> None:
    with progress_bar(200, "describe: tiles") as update:
        for _ in range(200):
            update(1)
    lines = capsys.readouterr().err.strip().splitlines()
    assert 5 <= len(lines) <= 11  # about every tenth of the work, not every tile
    pat = re.compile(r"^describe: tiles: (\d+)/200 \((\d+) %\), [\d.]+/s, ETA (\d+:\d\d|\?)$")
    done = [int(pat.match(line).group(1)) for line in lines]  # type: ignore[union-attr]
    assert done == sorted(done) and done[-1] == 200 and lines[-1].endswith("ETA 0:00")


def test_quiet_prints_nothing(capsys: pytest.CaptureFixture[str]) -> None:
    with progress_bar(10, "x", quiet=True) as update:
        update(10)
    assert capsys.readouterr().err == ""
