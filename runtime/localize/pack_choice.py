"""Which map pack a run localizes against, among the installed ones (:mod:`runtime.pack.store`).

With a rough prior position, the pack covering it; with one candidate, that one; otherwise (kidnapped) each
candidate is tried on the flight's first ``probe_s`` seconds and the one whose alignment becomes trusted first
(then: most registrations, then the most confident retrievals) is used. The choice and every probe's numbers
are the ``pack_selection`` record of ``run.json``. Errors name the request's fields (``packs``,
``prior``); the command maps them to its options.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from runtime.errors import ConfigError
from runtime.localize.conf import PipelineConf, RunConf
from runtime.localize.odometry import RecordedOdometry


@dataclass(frozen=True)
class PackRequest:
    """``pack``: one pack; or ``packs``: a directory of installed packs, with an optional rough ``prior``
    (lat, lon) and the probe length for a kidnapped choice."""

    pack: Path | None = None
    packs: Path | None = None
    prior: tuple[float, float] | None = None
    probe_s: float = 30.0

    def check(self) -> None:
        if self.pack is not None and self.packs is not None:
            raise ConfigError("pack/packs", "give either one pack or a directory of packs, not both")
        if self.prior is not None and self.packs is None:
            raise ConfigError("prior", "only used with a directory of packs", hint="drop it, or give the packs")
        if not self.probe_s > 0:
            raise ConfigError("probe_s", f"must be positive, got {self.probe_s}")


@dataclass(frozen=True)
class PackCandidates:
    paths: list[Path]  # in the order to try them
    covering: list[Path]  # those covering the prior, nearest first (empty without a prior)


def pack_candidates(request: PackRequest) -> PackCandidates:
    from runtime.pack import store

    request.check()
    paths = store.packs_to_try(request.pack, request.packs, request.prior)
    prior, packs = request.prior, request.packs
    covering = [p.path for p in store.packs_covering(packs, prior[0], prior[1])] if prior and packs else []
    return PackCandidates(paths, covering)


def probe_score(doc: dict[str, Any], out: Path) -> dict[str, Any]:
    """What a probe run says about its pack: whether (and how soon) the alignment became trusted, and the
    mean best retrieval score (comparable between packs built with the same extractor and preset)."""
    c = doc["counts"]
    top1: list[float] = []
    try:
        from runtime.output import read_retrievals

        top1 = [float(r.scores[0]) for r in read_retrievals(out / "retrievals.csv") if len(r.scores)]
    except Exception:  # a probe without retrievals scores 0
        top1 = []
    return {"trusted_alignments": int(c.get("trusted_alignments", 0)), "alignments": int(c.get("alignments", 0)),
            "first_fix_s": doc.get("first_fix_s"), "retrievals": int(c.get("retrievals", 0)),
            "registered": int(c.get("registered", 0)),
            "mean_top1_score": float(sum(top1) / len(top1)) if top1 else 0.0}


def _rank(s: dict[str, Any]) -> tuple[float, ...]:
    ff = s["first_fix_s"]
    return (float(s["trusted_alignments"] > 0), -(ff if ff is not None else math.inf), float(s["registered"]),
            s["mean_top1_score"])


def choose_pack(
    conf: PipelineConf | RunConf, candidates: list[Path], flight: Any, out: Path, *,
    prior: tuple[float, float] | None, covering: list[Path], probe_s: float, odometry: RecordedOdometry | None,
    say: Callable[[str], None],
) -> tuple[Path, dict[str, Any]]:
    """The pack to localize against, and the record of how it was chosen (for ``run.json``). ``flight``: the
    flight folder, or the source spec of a bag (probes replay its start) or of live sensors (cannot be probed).
    Probe runs go to ``out/probe``."""
    from runtime.localize.pipeline import RunInputs
    from runtime.localize.pipeline import run as run_pipeline
    from runtime.sources import SourceSpec

    spec = flight if isinstance(flight, SourceSpec) else SourceSpec(flight=flight)
    sel: dict[str, Any] = {"candidates": [str(p) for p in candidates],
                           "prior_lat_lon": list(prior) if prior else None}
    if covering:
        return covering[0], {**sel, "method": "prior", "chosen": str(covering[0])}
    if len(candidates) == 1:
        return candidates[0], {**sel, "method": "single", "chosen": str(candidates[0])}
    if spec.live:
        raise ConfigError("packs", f"{len(candidates)} packs could cover the flight, and live sensors cannot "
                          "replay its start once per pack", hint="give a prior position, or one pack")
    rc = conf if isinstance(conf, RunConf) else None
    pipe = conf.pipeline if isinstance(conf, RunConf) else conf
    if spec.flight is not None:
        from runtime.flight import Flight

        fl = Flight.open(spec.flight)
        t = fl.frame_t_ns
        # replayed poses carry no VIO ground height: without a range finder every probe runs its own VIO, so
        # that all packs see the same altitude source
        reuse = fl.range is not None and len(fl.range.t_ns) > 0
        n = int(sum(1 for x in t if (int(x) - int(t[0])) * 1e-9 <= probe_s))
        probe_pipe = replace(pipe, max_frames=max(2, n), realtime=False)
    else:  # a bag is streamed: its first probe_s seconds of camera time
        reuse = spec.range_topic is not None
        probe_pipe = replace(pipe, max_duration_s=probe_s, realtime=False)
    probe_conf: PipelineConf | RunConf = probe_pipe if rc is None else replace(rc, pipeline=probe_pipe)
    probes: list[dict[str, Any]] = []
    odo = odometry
    for i, p in enumerate(candidates):
        pout = out / "probe" / f"{i:02d}_{p.name}"
        doc = run_pipeline(probe_conf, RunInputs(p, spec.flight, pout, None, source=spec), odometry=odo)
        if odo is None and reuse:  # the VIO runs once; the other packs replay its poses
            odo = RecordedOdometry(pout / "odometry.npz")
        s = {"pack": str(p), "pack_id": doc["pack"]["pack_id"], **probe_score(doc, pout)}
        probes.append(s)
        ff = "never" if s["first_fix_s"] is None else f"{s['first_fix_s']:.1f} s"
        say(f"  probe {p.name}: trusted alignments {s['trusted_alignments']}, first fix {ff}, "
            f"mean top-1 score {s['mean_top1_score']:.3f}")
    best = max(range(len(probes)), key=lambda k: _rank(probes[k]))
    return candidates[best], {**sel, "method": "probe", "probe_s": probe_s, "probe_frames": probe_pipe.max_frames,
                              "probes": probes, "chosen": str(candidates[best])}
