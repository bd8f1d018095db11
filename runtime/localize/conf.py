"""The run configuration of ``foundloc run``: the pipeline, the VIO and the VPR query settings in one frozen
:class:`RunConf`, resolved from the presets, then a configuration file, then explicit overrides.

A configuration file is YAML or JSON with the sections of :class:`RunConf` (``pipeline``, ``vio``, ``vpr``),
each a partial mapping merged over the previous layers; the ``run.json`` a run wrote is one too (its
``config`` holds the whole resolved configuration, the VIO's with the flight's IMU calibration applied), so
``foundloc run --conf OUT/run.json`` repeats that run. Errors name the setting (``pipeline.top_k``); the
command maps them to its options.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from runtime.config import coerce_fields, resolve, to_dict
from runtime.errors import ConfigError
from runtime.localize.fusion import Baseline, FusionConf
from runtime.localize.integrity import check_conf as check_integrity_conf
from runtime.localize.keyframes import KeyframeConf
from runtime.localize.strip import StripConf
from runtime.localize.strip import check_conf as check_strip_conf
from runtime.vio.conf import PRESETS as VIO_PRESETS
from runtime.vio.conf import VioConf, WhenBusy
from runtime.vpr.large import RegionConf
from runtime.vpr.verify import VerifyConf
from runtime.vpr.verify import check_conf as check_verify_conf


@dataclass(frozen=True)
class PipelineConf:
    baseline: Baseline = Baseline.FULL
    keyframes: KeyframeConf = field(default_factory=KeyframeConf)
    fusion: FusionConf = field(default_factory=FusionConf)
    top_k: int = 10
    queue_size: int = 2
    realtime: bool = False  # pace the replay at sensor rate (drops stale keyframes when VPR is busy)
    speed: float = 1.0  # realtime pacing factor (2.0: twice sensor rate)
    sync_vpr: bool = False  # query VPR inline (deterministic; for benchmarks)
    vio_preset: str = "default"
    heading_search_deg: float = 90.0  # rotation step of the query when no heading is known
    max_frames: int | None = None
    max_duration_s: float | None = None  # stop after this much camera time (pack probes of a bag)
    # A frame this many frame intervals late starts rows at camera rate from the IMU prediction (camera gap)
    camera_gap_factor: float = 1.5
    # Camera-gap rows' added position uncertainty, on top of the preintegration noise: sigma_v t + 0.5 a t^2,
    # sigma_v the velocity error of the VIO's last state (it exports no velocity covariance; 0.3 m/s is a
    # consumer-MEMS VIO), a the acceleration left unmodelled by the IMU alone (bias after the VIO's
    # estimate, vibration)
    gap_velocity_sigma_mps: float = 0.3
    gap_accel_sigma_mps2: float = 0.05
    # the same for odometries without an IMU prediction (recorded poses: constant velocity), where what is
    # unknown is the vehicle's own acceleration
    gap_manoeuvre_sigma_mps2: float = 2.0
    flush_every_s: float = 0.5
    progress_every_s: float = 10.0  # of flight time
    registration: bool = True  # sub-tile registration of each keyframe (FULL only; beyond the paper)
    # before the track is anchored, orthorectify keyframes with the heading of the last accepted registration
    registration_heading: bool = True
    # After this many compass-guided keyframes in a row without an accepted registration, each next one tries
    # the compass turned by the next offset: verification holds to about 10 deg of heading error (measured on
    # NAIP), so offsets 20 deg apart reach a compass biased by up to 50 deg; a registration then measures the
    # bias (its heading correction) and its heading takes over. Every other probe is the compass itself, so a
    # right compass over ground that does not register yet keeps half its keyframes. Empty: never probe.
    compass_probe_after: int = 3
    compass_probe_deg: tuple[float, ...] = (20.0, 0.0, -20.0, 0.0, 40.0, 0.0, -40.0, 0.0)
    vpr_stall_s: float = 30.0  # a VPR query running longer is abandoned and the worker restarted
    # How long the VPR thread may hold the interpreter before the frame thread gets it back (Python's switch
    # interval, 5 ms by default). Each of a frame's many returns from OpenCV/numpy waits up to that long while
    # the VPR thread runs Python: 1 ms took the frame latency p99 as fast as possible from 72 to 49 ms on
    # naip2012_dusk (bench/realtime.py, 2 cores), with the VPR thread no slower. Set for the run, then restored.
    gil_switch_ms: float = 1.0
    # once aligned, search the tiles near the fused position first (runtime.vpr.large.RegionConf: radius, weak test)
    region: RegionConf = field(default_factory=RegionConf)
    onnx_model: str | None = None  # describe keyframes with this `mapbuild export-onnx` model (onnxruntime)
    # the last few hundred metres of track mosaicked and matched against the map (runtime.localize.strip)
    strip: StripConf = field(default_factory=StripConf)

    def __post_init__(self) -> None:
        object.__setattr__(self, "baseline", Baseline(self.baseline))  # accept "nf" from config layers


@dataclass(frozen=True)
class VprRunConf:
    """Query-time settings of the VPR stage; what describes a place (extractor, vocabulary, VLAD, index) is
    the pack's own and is read from it."""

    threads: int | None = None  # the extractor's intra-op threads (None: the pack's extractor setting)
    exact_index: bool = False  # search the descriptors exhaustively even where the pack has an approximate index
    # spatial verification of the VLAD shortlist when the heading is known (runtime.vpr.verify; beyond the paper)
    verify: VerifyConf = field(default_factory=VerifyConf)
    # what the search may hold (the index and the screen's block cache), MB: a pack over it is refused at
    # start, naming this option. 2 GB: a drone computer's share for the map (a 100 km^2 map of the default
    # preset needs about 1.3 GB)
    memory_mb: float = 2048.0


@dataclass(frozen=True)
class RunConf:
    """Everything that decides a run's output. ``vio`` is the VIO configuration before the flight's IMU
    calibration (``runtime.vio.pipeline.conf_for_flight``, applied when the run opens the flight; the
    calibrated one is what ``run.json`` records)."""

    pipeline: PipelineConf = field(default_factory=PipelineConf)
    vio: VioConf = field(default_factory=VioConf)
    vpr: VprRunConf = field(default_factory=VprRunConf)


SECTIONS = ("pipeline", "vio", "vpr")

# What a run sets over the VIO presets: the smoother in a process of its own, so that no optimisation holds up the
# frame path (runtime.vio.remote); the VIO's own default, for its tests and benchmarks, is inline.
RUN_VIO: dict[str, Any] = {"backend": {"placement": "process"}}


def pipeline_conf(baseline: Baseline | str = Baseline.FULL, **settings: Any) -> PipelineConf:
    """The pipeline configuration of ``baseline`` with ``settings`` (fields of :class:`PipelineConf`, nested
    ones as mappings) over the defaults, checked as a run's would be."""
    return resolve_run_conf({"pipeline": {"baseline": baseline, **settings}}).pipeline


def run_conf(pipeline: PipelineConf) -> RunConf:
    """The run configuration of a pipeline configuration alone (the VIO of its preset, default VPR)."""
    if pipeline.vio_preset not in VIO_PRESETS:
        raise ConfigError("pipeline.vio_preset", f"unknown preset {pipeline.vio_preset!r}",
                          hint=f"choose one of {sorted(VIO_PRESETS)}")
    return RunConf(pipeline, resolve(VioConf, _merge(VIO_PRESETS[pipeline.vio_preset], RUN_VIO)), VprRunConf())


def resolve_run_conf(*layers: Mapping[str, Any] | None) -> RunConf:
    """:class:`RunConf` from the defaults with each layer (``{"pipeline": {...}, "vio": {...}, "vpr": {...}}``,
    partial) merged over the previous ones; the VIO section starts from the preset ``pipeline.vio_preset``
    names. A layer that names another VIO preset drops the VIO settings of the layers before it (they
    belonged to the other preset). Unknown settings and bad values raise :class:`ConfigError` naming them."""
    merged: dict[str, dict[str, Any]] = {s: {} for s in SECTIONS}
    for layer in layers:
        for section, values in (layer or {}).items():
            if section not in SECTIONS:
                raise ConfigError(section, "unknown section of the run configuration", hint=f"valid: {list(SECTIONS)}")
            if values is None:
                continue
            if not isinstance(values, Mapping):
                raise ConfigError(section, f"must be a mapping of settings, got {type(values).__name__}")
            preset = values.get("vio_preset") if section == "pipeline" else None
            if preset is not None and preset != merged["pipeline"].get("vio_preset", "default"):
                merged["vio"] = {}
            merged[section] = _merge(merged[section], values)
    pipeline = _section(PipelineConf, "pipeline", merged["pipeline"])
    if pipeline.vio_preset not in VIO_PRESETS:
        raise ConfigError("pipeline.vio_preset", f"unknown preset {pipeline.vio_preset!r}",
                          hint=f"choose one of {sorted(VIO_PRESETS)}")
    preset = resolve(VioConf, _merge(VIO_PRESETS[pipeline.vio_preset], RUN_VIO))
    vio = _section(VioConf, "vio", _merge(to_dict(preset), merged["vio"]))
    conf = RunConf(pipeline, vio, _section(VprRunConf, "vpr", merged["vpr"]))
    check_run_conf(conf)
    return conf


def check_run_conf(conf: RunConf) -> None:
    """Values no run can use, named by setting."""
    p = conf.pipeline
    if not p.speed > 0:
        raise ConfigError("pipeline.speed", f"must be positive, got {p.speed}")
    if not (math.isfinite(p.gil_switch_ms) and 0.05 <= p.gil_switch_ms <= 100):
        raise ConfigError("pipeline.gil_switch_ms", f"must be between 0.05 and 100 ms, got {p.gil_switch_ms}",
                          hint="1 ms keeps the frame thread's latency low; Python's own default is 5 ms")
    if p.top_k < 1:
        raise ConfigError("pipeline.top_k", f"must be at least 1, got {p.top_k}")
    if p.max_duration_s is not None and not p.max_duration_s > 0:
        raise ConfigError("pipeline.max_duration_s", f"must be positive, got {p.max_duration_s}")
    if p.max_frames is not None and p.max_frames < 1:
        raise ConfigError("pipeline.max_frames", f"must be at least 1, got {p.max_frames}")
    if p.compass_probe_after < 1:
        raise ConfigError("pipeline.compass_probe_after", f"must be at least 1, got {p.compass_probe_after}",
                          hint="an empty pipeline.compass_probe_deg turns the probes off")
    if not all(math.isfinite(d) and abs(d) < 180 for d in p.compass_probe_deg):
        raise ConfigError("pipeline.compass_probe_deg", f"offsets must be finite degrees in (-180, 180), "
                          f"got {list(p.compass_probe_deg)}")
    if conf.vpr.threads is not None and conf.vpr.threads < 1:
        raise ConfigError("vpr.threads", f"must be at least 1, got {conf.vpr.threads}")
    check_verify_conf(conf.vpr.verify, "vpr.verify")
    check_integrity_conf(conf.pipeline.fusion.integrity, "pipeline.fusion.integrity")
    acc = conf.pipeline.fusion.map_accuracy_m
    if acc is not None and not (math.isfinite(acc) and acc >= 0):
        raise ConfigError("pipeline.fusion.map_accuracy_m", f"must be a distance of 0 m or more, got {acc}")
    check_strip_conf(conf.pipeline.strip, "pipeline.strip")
    defer = conf.vio.backend.defer_max_s
    if not (math.isfinite(defer) and 0 <= defer <= conf.vio.backend.lag_s):
        raise ConfigError("vio.backend.defer_max_s", f"must be between 0 and vio.backend.lag_s "
                          f"({conf.vio.backend.lag_s} s), got {defer}",
                          hint="0 waits for the back end at once, like vio.backend.when_busy: wait")


def resolve_when_busy(vio: VioConf, paced: bool) -> VioConf:
    """``vio`` with ``backend.when_busy`` resolved for the run (``WhenBusy.AUTO``): a paced or live run defers a
    keyframe while the back end is busy (its frames are never held up), a replay as fast as possible waits for it
    (its output does not depend on the machine's timing)."""
    b = vio.backend
    if b.when_busy is not WhenBusy.AUTO:
        return vio
    return replace(vio, backend=replace(b, when_busy=WhenBusy.DEFER if paced else WhenBusy.WAIT))


def read_conf_file(path: Path) -> dict[str, Any]:
    """The layer a configuration file gives: YAML or JSON with the sections of :class:`RunConf`, or the
    ``run.json`` of an earlier run (its ``config``)."""
    import yaml

    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError("conf", f"{path}: cannot read ({exc.strerror or exc})",
                          hint="give a YAML/JSON run configuration or an earlier run's run.json") from None
    try:
        doc = json.loads(text) if path.suffix == ".json" else yaml.safe_load(text)
    except (json.JSONDecodeError, yaml.YAMLError) as exc:
        raise ConfigError("conf", f"{path}: not valid {'JSON' if path.suffix == '.json' else 'YAML'} "
                          f"({' '.join(str(exc).split())})") from None
    if isinstance(doc, Mapping) and "config" in doc and "version" in doc:  # an earlier run's run.json
        doc = doc["config"]
    if not isinstance(doc, Mapping):
        raise ConfigError("conf", f"{path}: holds no mapping of settings", hint=f"sections: {list(SECTIONS)}")
    return dict(doc)


def _merge(base: Mapping[str, Any], over: Mapping[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, Mapping) and isinstance(out.get(k), Mapping) else v
    return out


def _section(cls: type[Any], name: str, values: Mapping[str, Any]) -> Any:
    """``cls`` from ``values`` (JSON form, nested mappings allowed); errors name ``section.setting``."""
    try:
        return resolve(cls, _coerce(cls, values))
    except ConfigError as exc:
        raise ConfigError(f"{name}.{exc.option}", exc.message.split(": ", 1)[-1], hint=exc.hint) from None
    except (TypeError, ValueError) as exc:
        raise ConfigError(name, f"bad value ({exc})") from None


def _coerce(cls: type[Any], values: Mapping[str, Any]) -> dict[str, Any]:
    """Field values in their types, recursively (Enums by value, tuples from lists, nested configs)."""
    import dataclasses
    import typing

    hints = typing.get_type_hints(cls)
    out = coerce_fields(cls, {k: v for k, v in values.items() if not isinstance(v, Mapping)})
    for k, v in values.items():
        if isinstance(v, Mapping):
            tp = hints.get(k)
            out[k] = _coerce(tp, v) if isinstance(tp, type) and dataclasses.is_dataclass(tp) else v
    return out
