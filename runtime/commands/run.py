"""``foundloc run --pack PACK --flight FLIGHT --out OUT``: localize a flight from a kidnapped start.

The run configuration (:mod:`runtime.localize.conf`: pipeline, VIO, VPR) is resolved from the presets, then
``--conf FILE`` (YAML/JSON, or the ``run.json`` of an earlier run, which repeats that run), then the options
given here; ``run.json`` records it whole.

``--packs DIR`` instead of ``--pack`` chooses among the installed packs (:mod:`runtime.localize.pack_choice`):
with a rough ``--prior-lat/--prior-lon`` the pack covering it; otherwise (kidnapped) each candidate is tried on
the flight's first ``--probe-s`` seconds and the one whose alignment becomes trusted first (then: most
consistent retrievals) is used. The choice and every probe's numbers go to ``run.json`` ("pack_selection").

``--bag FILE --image-topic T --imu-topic T`` instead of ``--flight`` replays a ROS 1 / ROS 2 bag, streamed as it
is read (no conversion; ``foundloc convert`` writes a flight folder when one is wanted). With ``--gnss-topic`` the
bag's NavSatFix ground truth is written to ``OUT/truth`` (a flight folder with only ``gnss0``), which
``foundloc eval OUT`` scores against.

``--live-camera DEV --mavlink-in URL --camera sensor.yaml`` runs on the drone's sensors: a camera through OpenCV
(index, ``/dev/videoN``, GStreamer pipeline, or a video file for bench tests) and the autopilot's IMU over MAVLink
(:mod:`runtime.sources.live`). It runs until the camera ends, ``--max-frames`` / ``--max-duration-s``, or Ctrl-C
/ SIGTERM, which finish the outputs (``run.json`` says ``interrupted``).

Writes ``OUT/trajectory.csv``, ``OUT/trajectory.tum`` and ``OUT/run.json`` (../shared/docs/flight-format.md),
and when the run ends the track for GIS tools, ``OUT/trajectory.geojson`` and ``OUT/trajectory.gpx``
(:mod:`runtime.gis`).
A finished run with the same resolved configuration is not redone unless ``--overwrite``.
"""

from __future__ import annotations

import contextlib
import json
import signal
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, fields
from pathlib import Path
from typing import Annotated, Any

import typer

from runtime.cli_common import OnnxOpt, OverwriteOpt, PacksOpt, error_boundary, option_errors
from runtime.config import to_dict
from runtime.errors import ConfigError, ExtractorMismatchError
from runtime.gis import write_gis
from runtime.localize.conf import RunConf, pipeline_conf, read_conf_file, resolve_run_conf
from runtime.localize.fusion import Baseline
from runtime.localize.pack_choice import PackCandidates, PackRequest, choose_pack, pack_candidates
from runtime.localize.pipeline import RecordedOdometry, RunInputs
from runtime.localize.pipeline import run as run_pipeline
from runtime.output import RUN_JSON, TRAJECTORY_CSV, TrajectoryRow
from runtime.sources import SourceSpec

# the settings and inputs the options give, by the names library errors use for them
OPTION_OF = {
    "pipeline.baseline": "--baseline", "pipeline.realtime": "--realtime", "pipeline.speed": "--speed",
    "pipeline.sync_vpr": "--sync-vpr", "pipeline.top_k": "-k/--top-k", "pipeline.vio_preset": "--vio-preset",
    "pipeline.max_frames": "--max-frames", "pipeline.max_duration_s": "--max-duration-s",
    "pipeline.onnx_model": "--onnx", "pipeline.keyframes.every_m": "--keyframe-every-m",
    "pipeline.keyframes.every_s": "--keyframe-every-s", "retrievals": "--retrievals", "odometry": "--odometry",
    "pack": "--pack", "packs": "--packs", "pack/packs": "--pack/--packs", "prior": "--prior-lat/--prior-lon",
    "probe_s": "--probe-s", "conf": "--conf",
}

# kept for the scripts that build a pipeline configuration the way the command does
build_conf = pipeline_conf


@contextlib.contextmanager
def _stop_on_sigterm(live: bool) -> Iterator[threading.Event | None]:
    """On live sensors, SIGTERM (``systemctl stop``) ends the run at the next sample with the outputs
    finished (the handler only sets a flag, so no write is cut in half); a second SIGTERM interrupts at once."""
    if not live or threading.current_thread() is not threading.main_thread():
        yield None
        return
    stop = threading.Event()

    def handler(signum: int, frame: Any) -> None:
        if stop.is_set():
            raise KeyboardInterrupt
        stop.set()

    old = signal.signal(signal.SIGTERM, handler)
    try:
        yield stop
    finally:
        signal.signal(signal.SIGTERM, old)


@dataclass(frozen=True)
class RunOptions:
    """The options of ``foundloc run`` as given (None: not given)."""

    pack: Path | None
    packs: Path | None
    prior_lat: float | None
    prior_lon: float | None
    probe_s: float
    flight: Path | None
    bag: Path | None
    image_topic: str | None
    imu_topic: str | None
    camera: Path | None
    imu_yaml: Path | None
    range_topic: str | None
    baro_topic: str | None
    heading_topic: str | None
    gnss_topic: str | None
    live_camera: str | None
    mavlink_in: str | None
    max_duration_s: float | None
    out: Path | None
    baseline: Baseline | None
    retrievals: Path | None
    mavlink: str | None
    mavlink_mode: str
    mavlink_rate: float | None
    realtime: bool
    speed: float | None
    sync_vpr: bool
    top_k: int | None
    keyframe_every_m: float | None
    keyframe_every_s: float | None
    vio_preset: str | None
    conf_file: Path | None
    max_frames: int | None
    odometry: Path | None
    overwrite: bool
    quiet: bool
    onnx: Path | None

    @property
    def prior(self) -> tuple[float, float] | None:
        return (self.prior_lat, self.prior_lon) if self.prior_lat is not None and self.prior_lon is not None else None

    def flag_layer(self) -> dict[str, Any]:
        """The run configuration the options set (only those given; flags that are off set nothing)."""
        kf = {"every_m": self.keyframe_every_m, "every_s": self.keyframe_every_s}
        pipe = {"baseline": self.baseline, "speed": self.speed, "top_k": self.top_k, "vio_preset": self.vio_preset,
                "max_frames": self.max_frames, "max_duration_s": self.max_duration_s,
                "onnx_model": str(self.onnx) if self.onnx is not None else None,
                "realtime": True if self.realtime else None, "sync_vpr": True if self.sync_vpr else None,
                "keyframes": {k: v for k, v in kf.items() if v is not None}}
        return {"pipeline": {k: v for k, v in pipe.items() if v is not None and v != {}}}


@error_boundary
def command(
    pack: Annotated[Path | None, typer.Option("--pack", help="Map pack directory (NAME.fpack).")] = None,
    packs: PacksOpt = None,
    prior_lat: Annotated[float | None, typer.Option(
        "--prior-lat", help="With --packs: rough latitude of the flight (deg), to pick the covering pack.")] = None,
    prior_lon: Annotated[float | None, typer.Option("--prior-lon", help="With --packs: rough longitude (deg).")] = None,
    probe_s: Annotated[float, typer.Option(
        "--probe-s", help="With --packs and no covering prior: flight seconds each candidate is tried on.")] = 30.0,
    flight: Annotated[Path | None, typer.Option("--flight", help="Flight recording folder (EuRoC layout).")] = None,
    bag: Annotated[Path | None, typer.Option(
        "--bag", help="ROS 1 .bag, ROS 2 bag folder, .mcap or .db3 to replay instead of --flight.")] = None,
    image_topic: Annotated[str | None, typer.Option("--image-topic", help="With --bag: camera topic.")] = None,
    imu_topic: Annotated[str | None, typer.Option("--imu-topic", help="With --bag: sensor_msgs/Imu topic.")] = None,
    camera: Annotated[Path | None, typer.Option(
        "--camera", help="With --bag: camera sensor.yaml (default: the bag's camera_info); with --live-camera: "
                         "required.")] = None,
    imu_yaml: Annotated[Path | None, typer.Option(
        "--imu-yaml", help="With --bag or --live-camera: IMU sensor.yaml (Kalibr noise densities, T_BS, optional "
        "accelerometer_bias calibration); a bag carries none (default: a consumer MEMS IMU).")] = None,
    range_topic: Annotated[str | None, typer.Option("--range-topic", help="With --bag: sensor_msgs/Range.")] = None,
    baro_topic: Annotated[str | None, typer.Option("--baro-topic", help="With --bag: FluidPressure.")] = None,
    heading_topic: Annotated[str | None, typer.Option("--heading-topic", help="With --bag: compass.")] = None,
    gnss_topic: Annotated[str | None, typer.Option(
        "--gnss-topic", help="With --bag: NavSatFix (ground truth for eval only).")] = None,
    live_camera: Annotated[str | None, typer.Option(
        "--live-camera", help="Live camera instead of --flight: index, /dev/videoN, GStreamer pipeline or video "
                              "file (with --mavlink-in and --camera).")] = None,
    mavlink_in: Annotated[str | None, typer.Option(
        "--mavlink-in", help="With --live-camera: the autopilot's IMU/attitude link (e.g. udpin:0.0.0.0:14550, "
                             "/dev/ttyAMA0:921600); may differ from --mavlink.")] = None,
    max_duration_s: Annotated[float | None, typer.Option(
        "--max-duration-s", help="Stop after this many seconds of camera time.")] = None,
    out: Annotated[Path | None, typer.Option(
        "--out", "-o", help="Output folder for trajectory.csv/.tum and run.json.")] = None,
    baseline: Annotated[Baseline | None, typer.Option(
        "--baseline", help="Method (the paper's Table II rows; default full).")] = None,
    retrievals: Annotated[Path | None, typer.Option(
        "--retrievals", help="External VPR candidates (CSV, see flight-format.md) replacing the VPR stage.")] = None,
    mavlink: Annotated[str | None, typer.Option(
        "--mavlink", help="Send each position to the autopilot (URL, e.g. udpout:127.0.0.1:14550).")] = None,
    mavlink_mode: Annotated[str, typer.Option(
        "--mavlink-mode", help="gps_input or vision_position_estimate.")] = "gps_input",
    mavlink_rate: Annotated[float | None, typer.Option("--mavlink-rate", help="Max messages per second.")] = None,
    realtime: Annotated[bool, typer.Option("--realtime", help="Pace the replay at sensor rate; report latencies.")] = (
        False
    ),
    speed: Annotated[float | None, typer.Option("--speed", help="With --realtime: replay speed factor (1).")] = None,
    sync_vpr: Annotated[bool, typer.Option(
        "--sync-vpr", help="Query VPR inline on the frame path (deterministic; for benchmarks).")] = False,
    top_k: Annotated[int | None, typer.Option("-k", "--top-k", help="VPR candidates per keyframe (10).")] = None,
    keyframe_every_m: Annotated[float | None, typer.Option("--keyframe-every-m", help="Keyframe distance.")] = None,
    keyframe_every_s: Annotated[float | None, typer.Option("--keyframe-every-s", help="Keyframe interval.")] = None,
    vio_preset: Annotated[str | None, typer.Option(
        "--vio-preset", help="VIO preset (runtime.vio.conf; default: default).")] = None,
    conf_file: Annotated[Path | None, typer.Option(
        "--conf", help="Run configuration (YAML/JSON: pipeline, vio, vpr sections), or an earlier run's run.json "
        "to repeat it; options given as well override it.")] = None,
    max_frames: Annotated[int | None, typer.Option("--max-frames", help="Stop after this many frames.")] = None,
    odometry: Annotated[Path | None, typer.Option(
        "--odometry", help="Replay the VIO poses (odometry.npz) of an earlier run of this flight.")] = None,
    overwrite: OverwriteOpt = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress lines.")] = False,
    onnx: OnnxOpt = None,
) -> None:
    """Localize a flight in the map pack's frame (kidnapped start: no initial pose or heading)."""
    given = dict(locals())
    o = RunOptions(**{f.name: given[f.name] for f in fields(RunOptions)})
    with option_errors(OPTION_OF):
        if o.out is None:
            raise ConfigError("--out", "missing", hint="give the output folder: --out OUT")
        spec, bag_meta = _source(o)
        if (o.prior_lat is None) != (o.prior_lon is None):
            raise ConfigError("--prior-lat/--prior-lon", "give both or neither")
        found = pack_candidates(PackRequest(o.pack, o.packs, o.prior, o.probe_s))
        conf = _resolve(o)
        _check_inputs(o, conf, found.paths)
        if _already_done(o, o.out, conf, found, spec):
            typer.echo(f"{o.out}: already localized with this configuration (use --overwrite to redo)")
            return
        try:
            _run(o, o.out, conf, found, spec, bag_meta)
        except ExtractorMismatchError as exc:
            if conf.pipeline.onnx_model is None:
                raise
            raise ConfigError("--onnx", exc.message, hint=exc.hint) from None


def _resolve(o: RunOptions) -> RunConf:
    """Presets, then ``--conf FILE``, then the options given."""
    file_layer = read_conf_file(o.conf_file) if o.conf_file is not None else None
    return resolve_run_conf(file_layer, o.flag_layer())


def _source(o: RunOptions) -> tuple[SourceSpec, dict[str, Any]]:
    """The sensor source the options name (a flight folder, a bag, live sensors), and the bag's record."""
    bag_opts = {"--image-topic": o.image_topic, "--imu-topic": o.imu_topic, "--camera": o.camera,
                "--imu-yaml": o.imu_yaml, "--range-topic": o.range_topic, "--baro-topic": o.baro_topic,
                "--heading-topic": o.heading_topic, "--gnss-topic": o.gnss_topic}
    sources = (("--flight", o.flight), ("--bag", o.bag), ("--live-camera", o.live_camera))
    given = [k for k, v in sources if v is not None]
    if len(given) > 1:
        raise ConfigError("/".join(given), f"give one sensor source, not {' and '.join(given)}",
                          hint="--flight FLIGHT, --bag FILE, or --live-camera DEV --mavlink-in URL")
    if not given:
        raise ConfigError("--flight", "missing", hint="give the recording (--flight FLIGHT), a bag (--bag FILE) "
                          "or live sensors (--live-camera DEV --mavlink-in URL --camera sensor.yaml)")
    if o.live_camera is not None:
        extra = [k for k, v in bag_opts.items() if v is not None and k not in ("--camera", "--imu-yaml")]
        if extra:
            raise ConfigError(extra[0], "only used with --bag", hint="drop it: live sensors have no topics")
        if o.mavlink_in is None:
            raise ConfigError("--mavlink-in", "required with --live-camera",
                              hint="the autopilot's link for its IMU, e.g. udpin:0.0.0.0:14550")
        if o.camera is None:
            raise ConfigError("--camera", "required with --live-camera", hint="pass the camera's sensor.yaml")
        return SourceSpec(camera_device=o.live_camera, mavlink=o.mavlink_in, camera=o.camera,
                          imu_yaml=o.imu_yaml), {}
    if o.mavlink_in is not None:
        raise ConfigError("--mavlink-in", "only used with --live-camera", hint="drop it, or add --live-camera DEV")
    if o.bag is None:
        extra = [k for k, v in bag_opts.items() if v is not None]
        if extra:
            raise ConfigError(extra[0], "only used with --bag", hint="drop it, or replay a bag with --bag FILE")
        return SourceSpec(flight=o.flight), {}
    if o.image_topic is None or o.imu_topic is None:
        raise ConfigError("--image-topic" if o.image_topic is None else "--imu-topic", "required with --bag",
                          hint="name the bag's camera and IMU topics (see `foundloc doctor` or the bag's info)")
    from runtime.sources.bag import BagTopics

    topics = BagTopics(o.image_topic, o.imu_topic, o.range_topic, o.baro_topic, o.heading_topic, o.gnss_topic)
    # streamed as it is read; the NavSatFix truth (if any) goes to OUT/truth for eval, never to the localizer
    spec = SourceSpec(bag=o.bag, image_topic=o.image_topic, imu_topic=o.imu_topic, range_topic=o.range_topic,
                      baro_topic=o.baro_topic, heading_topic=o.heading_topic, gnss_topic=o.gnss_topic,
                      camera=o.camera, imu_yaml=o.imu_yaml, include_ground_truth=o.gnss_topic is not None)
    return spec, {"bag": {"path": str(o.bag), "topics": {k.value: v for k, v in topics.by_stream().items()},
                          "streamed": True}}


def _check_inputs(o: RunOptions, conf: RunConf, candidates: list[Path]) -> None:
    """Options that cannot go together with the resolved configuration."""
    vio_ip = conf.pipeline.baseline is Baseline.VIO_IP
    if o.live_camera is not None and (o.odometry is not None or o.retrievals is not None or vio_ip):
        opt = "--odometry" if o.odometry is not None else "--retrievals" if o.retrievals is not None else "--baseline"
        raise ConfigError(opt, "replays a recording; live sensors cannot use it", hint=f"drop {opt}")
    if o.retrievals is not None and len(candidates) > 1:
        raise ConfigError("--retrievals", "tile ids belong to one pack; with --packs several packs are candidates",
                          hint="use --pack PACK with --retrievals")
    if o.retrievals is not None and vio_ip:
        raise ConfigError("--retrievals", "the vio-ip baseline uses no retrievals", hint="drop one of the two")
    onnx = conf.pipeline.onnx_model
    if onnx is not None:
        if o.retrievals is not None or vio_ip:
            raise ConfigError("--onnx", "describes keyframes for VPR, which this run does not do",
                              hint="drop --onnx (or --retrievals / --baseline vio-ip)")
        if not Path(onnx).is_file():
            raise ConfigError("--onnx", f"{onnx}: no such ONNX model", hint="write one with `mapbuild export-onnx`")


def _already_done(o: RunOptions, out: Path, conf: RunConf, found: PackCandidates, spec: SourceSpec) -> bool:
    """A finished run in ``out`` with the same configuration and inputs (never with an autopilot attached
    or on live sensors: those always fly)."""
    done = out / RUN_JSON
    if not done.is_file() or o.overwrite or o.mavlink is not None or o.live_camera is not None:
        return False
    try:
        prev = json.loads(done.read_text(encoding="utf-8"))
    except json.JSONDecodeError:
        return False
    sel = prev.get("pack_selection") or {}
    same_inputs = prev.get("retrievals") == (str(o.retrievals) if o.retrievals else None) and \
        prev.get("odometry_replay") == (str(o.odometry) if o.odometry else None) and \
        sel.get("candidates") == [str(p) for p in found.paths] and \
        sel.get("prior_lat_lon") == (list(o.prior) if o.prior else None) and prev.get("source") == spec.describe()
    return bool(prev.get("complete")) and prev.get("config_requested") == to_dict(conf) and same_inputs


def _run(o: RunOptions, out: Path, conf: RunConf, found: PackCandidates, spec: SourceSpec,
         bag_meta: dict[str, Any]) -> None:
    say = (lambda s: None) if o.quiet else (lambda s: typer.echo(s, err=True))
    if o.live_camera is not None and (out / TRAJECTORY_CSV).is_file() and not o.overwrite:
        # a restart on the drone (systemd Restart=) must not truncate the trajectory flown so far
        kept = out.with_name(f"{out.name}.{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}")
        out.rename(kept)
        typer.echo(f"foundloc run: the previous live run in {out} was kept as {kept}", err=True)
    odo = RecordedOdometry(o.odometry) if o.odometry is not None else None
    chosen, selection = choose_pack(conf, found.paths, o.flight if o.flight is not None else spec, out,
                                    prior=o.prior, covering=found.covering, probe_s=o.probe_s, odometry=odo, say=say)
    if o.packs is not None:
        typer.echo(f"pack: {chosen.name} (chosen by {selection['method']} among {len(found.paths)} in {o.packs})",
                   err=True)
    say(f"foundloc run: {spec.path} on {chosen} ({conf.pipeline.baseline.value})")
    sinks: list[Callable[[TrajectoryRow], object]] = []
    link = None
    if o.mavlink is not None:
        from runtime.mavlink_out import MavlinkOutput

        link = MavlinkOutput(o.mavlink, o.mavlink_mode, o.mavlink_rate)
        sinks.append(link.send_row)
    try:
        with _stop_on_sigterm(spec.live) as stop:
            doc = run_pipeline(conf, RunInputs(chosen, o.flight, out, o.retrievals, source=spec), progress=say,
                               odometry=odo, sinks=sinks, meta={"pack_selection": selection, **bag_meta}, stop=stop)
    finally:
        if link is not None:
            link.close()
    if link is not None:
        typer.echo(f"mavlink {o.mavlink}: {link.counts}")
    try:
        write_gis(out)
    except OSError as exc:  # the CSV is the record: a full disk costs only its GIS copies (python -m runtime.gis)
        typer.echo(f"foundloc run: {out}: trajectory.geojson/.gpx not written ({exc.strerror or exc})", err=True)
    rtf, ff = doc.get("real_time_factor"), doc.get("first_fix_s")
    lat = doc["timings"].get("frame_latency", {})
    typer.echo(
        f"{out}: {doc['counts']['frames']} frames, first fix "
        f"{'never' if ff is None else f'{ff:.1f} s'}, real-time factor {rtf:.2f}, "
        f"frame latency p50 {lat.get('p50_ms', float('nan')):.1f} ms p99 {lat.get('p99_ms', float('nan')):.1f} ms"
    )
    behind = _fell_behind(doc)
    if behind:
        typer.echo(f"{out}: the machine fell behind: {behind} (no frame was held for them)")


def _fell_behind(doc: dict[str, Any]) -> str:
    """What a run skipped to keep its frames on time (live and paced runs), in words; empty when nothing."""
    c = doc["counts"]
    parts = [(c.get("keyframes_dropped") or 0, "VPR keyframes dropped"),
             (doc.get("vio_backend_deferred") or 0, "VIO keyframes deferred"),
             (c.get("frames_dropped") or 0, "camera frames dropped")]
    return ", ".join(f"{n} {what}" for n, what in parts if n)
