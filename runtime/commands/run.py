"""``foundloc run --pack PACK --flight FLIGHT --out OUT``: localize a flight from a kidnapped start.

``--packs DIR`` instead of ``--pack`` chooses among the installed packs (:mod:`runtime.pack.store`): with a
rough ``--prior-lat/--prior-lon`` the pack covering it; otherwise (kidnapped) each candidate is tried on the
flight's first ``--probe-s`` seconds and the one whose alignment becomes trusted first (then: most
consistent retrievals) is used. The choice and every probe's numbers go to ``run.json`` ("pack_selection").

``--bag FILE --image-topic T --imu-topic T`` instead of ``--flight`` replays a ROS 1 / ROS 2 bag, streamed as it
is read (no conversion; ``foundloc convert`` writes a flight folder when one is wanted). With ``--gnss-topic`` the
bag's NavSatFix ground truth is written to ``OUT/truth`` (a flight folder with only ``gnss0``), which
``foundloc eval OUT`` scores against.

``--live-camera DEV --mavlink-in URL --camera sensor.yaml`` runs on the drone's sensors: a camera through OpenCV
(index, ``/dev/videoN``, GStreamer pipeline, or a video file for bench tests) and the autopilot's IMU over MAVLink
(:mod:`runtime.sources.live`). It runs until the camera ends, ``--max-frames`` / ``--max-duration-s``, or Ctrl-C
/ SIGTERM, which finish the outputs (``run.json`` says ``interrupted``).

Writes ``OUT/trajectory.csv``, ``OUT/trajectory.tum`` and ``OUT/run.json`` (../shared/docs/flight-format.md).
A finished run with the same resolved configuration is not redone unless ``--overwrite``.
"""

from __future__ import annotations

import contextlib
import json
import math
import signal
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import replace
from pathlib import Path
from typing import Annotated, Any

import typer

from runtime.cli_common import OnnxOpt, OverwriteOpt, PacksOpt, error_boundary
from runtime.config import resolve, to_dict
from runtime.errors import ConfigError
from runtime.localize.fusion import Baseline
from runtime.localize.pipeline import PipelineConf, RecordedOdometry, RunInputs
from runtime.localize.pipeline import run as run_pipeline
from runtime.output import RUN_JSON, TRAJECTORY_CSV, TrajectoryRow
from runtime.sources import SourceSpec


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


def build_conf(
    baseline: Baseline = Baseline.FULL,
    *,
    realtime: bool = False,
    speed: float = 1.0,
    sync_vpr: bool = False,
    top_k: int = 10,
    keyframe_every_m: float | None = None,
    keyframe_every_s: float | None = None,
    vio_preset: str = "default",
    max_frames: int | None = None,
) -> PipelineConf:
    if speed <= 0:
        raise ConfigError("--speed", f"must be positive, got {speed}")
    if top_k < 1:
        raise ConfigError("-k/--top-k", f"must be at least 1, got {top_k}")
    kf: dict[str, float] = {}
    if keyframe_every_m is not None:
        kf["every_m"] = keyframe_every_m
    if keyframe_every_s is not None:
        kf["every_s"] = keyframe_every_s
    return resolve(PipelineConf, {
        "baseline": baseline, "realtime": realtime, "speed": speed, "sync_vpr": sync_vpr, "top_k": top_k,
        "keyframes": kf, "vio_preset": vio_preset, "max_frames": max_frames,
    })


def _probe_score(doc: dict[str, Any], out: Path) -> dict[str, Any]:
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
    conf: PipelineConf, candidates: list[Path], flight: Path | SourceSpec, out: Path, *,
    prior: tuple[float, float] | None, covering: list[Path], probe_s: float, odometry: RecordedOdometry | None,
    say: Callable[[str], None],
) -> tuple[Path, dict[str, Any]]:
    """The pack to localize against, and the record of how it was chosen (for ``run.json``). ``flight``: the
    flight folder, or the source spec of a bag (probes replay its start) or of live sensors (cannot be probed)."""
    spec = flight if isinstance(flight, SourceSpec) else SourceSpec(flight=flight)
    sel: dict[str, Any] = {"candidates": [str(p) for p in candidates],
                           "prior_lat_lon": list(prior) if prior else None}
    if covering:
        return covering[0], {**sel, "method": "prior", "chosen": str(covering[0])}
    if len(candidates) == 1:
        return candidates[0], {**sel, "method": "single", "chosen": str(candidates[0])}
    if spec.live:
        raise ConfigError("--packs", f"{len(candidates)} packs could cover the flight, and live sensors cannot "
                          "replay its start once per pack", hint="give --prior-lat/--prior-lon, or --pack PACK")
    if spec.flight is not None:
        from runtime.flight import Flight

        fl = Flight.open(spec.flight)
        t = fl.frame_t_ns
        # replayed poses carry no VIO ground height: without a range finder every probe runs its own VIO, so
        # that all packs see the same altitude source
        reuse = fl.range is not None and len(fl.range.t_ns) > 0
        n = int(sum(1 for x in t if (int(x) - int(t[0])) * 1e-9 <= probe_s))
        probe_conf = replace(conf, max_frames=max(2, n), realtime=False)
    else:  # a bag is streamed: its first probe_s seconds of camera time
        reuse = spec.range_topic is not None
        probe_conf = replace(conf, max_duration_s=probe_s, realtime=False)
    probes: list[dict[str, Any]] = []
    odo = odometry
    for i, p in enumerate(candidates):
        pout = out / "probe" / f"{i:02d}_{p.name}"
        doc = run_pipeline(probe_conf, RunInputs(p, spec.flight, pout, None, source=spec), odometry=odo)
        if odo is None and reuse:  # the VIO runs once; the other packs replay its poses
            odo = RecordedOdometry(pout / "odometry.npz")
        s = {"pack": str(p), "pack_id": doc["pack"]["pack_id"], **_probe_score(doc, pout)}
        probes.append(s)
        ff = "never" if s["first_fix_s"] is None else f"{s['first_fix_s']:.1f} s"
        say(f"  probe {p.name}: trusted alignments {s['trusted_alignments']}, first fix {ff}, "
            f"mean top-1 score {s['mean_top1_score']:.3f}")
    best = max(range(len(probes)), key=lambda k: _rank(probes[k]))
    return candidates[best], {**sel, "method": "probe", "probe_s": probe_s, "probe_frames": probe_conf.max_frames,
                              "probes": probes, "chosen": str(candidates[best])}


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
    baseline: Annotated[Baseline, typer.Option("--baseline", help="Method (the paper's Table II rows).")] = (
        Baseline.FULL
    ),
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
    speed: Annotated[float, typer.Option("--speed", help="With --realtime: replay speed factor.")] = 1.0,
    sync_vpr: Annotated[bool, typer.Option(
        "--sync-vpr", help="Query VPR inline on the frame path (deterministic; for benchmarks).")] = False,
    top_k: Annotated[int, typer.Option("-k", "--top-k", help="VPR candidates per keyframe.")] = 10,
    keyframe_every_m: Annotated[float | None, typer.Option("--keyframe-every-m", help="Keyframe distance.")] = None,
    keyframe_every_s: Annotated[float | None, typer.Option("--keyframe-every-s", help="Keyframe interval.")] = None,
    vio_preset: Annotated[str, typer.Option("--vio-preset", help="VIO preset (runtime.vio.conf).")] = "default",
    max_frames: Annotated[int | None, typer.Option("--max-frames", help="Stop after this many frames.")] = None,
    odometry: Annotated[Path | None, typer.Option(
        "--odometry", help="Replay the VIO poses (odometry.npz) of an earlier run of this flight.")] = None,
    overwrite: OverwriteOpt = False,
    quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress lines.")] = False,
    onnx: OnnxOpt = None,
) -> None:
    """Localize a flight in the map pack's frame (kidnapped start: no initial pose or heading)."""
    if out is None:
        raise ConfigError("--out", "missing", hint="give the output folder: --out OUT")
    bag_opts = {"--image-topic": image_topic, "--imu-topic": imu_topic, "--camera": camera, "--imu-yaml": imu_yaml,
                "--range-topic": range_topic, "--baro-topic": baro_topic, "--heading-topic": heading_topic,
                "--gnss-topic": gnss_topic}
    given = [k for k, v in (("--flight", flight), ("--bag", bag), ("--live-camera", live_camera)) if v is not None]
    if len(given) > 1:
        raise ConfigError("/".join(given), f"give one sensor source, not {' and '.join(given)}",
                          hint="--flight FLIGHT, --bag FILE, or --live-camera DEV --mavlink-in URL")
    if not given:
        raise ConfigError("--flight", "missing", hint="give the recording (--flight FLIGHT), a bag (--bag FILE) "
                          "or live sensors (--live-camera DEV --mavlink-in URL --camera sensor.yaml)")
    if live_camera is not None:
        extra = [k for k, v in bag_opts.items() if v is not None and k not in ("--camera", "--imu-yaml")]
        if extra:
            raise ConfigError(extra[0], "only used with --bag", hint="drop it: live sensors have no topics")
        if mavlink_in is None:
            raise ConfigError("--mavlink-in", "required with --live-camera",
                              hint="the autopilot's link for its IMU, e.g. udpin:0.0.0.0:14550")
        if camera is None:
            raise ConfigError("--camera", "required with --live-camera", hint="pass the camera's sensor.yaml")
        if odometry is not None or retrievals is not None or baseline is Baseline.VIO_IP:
            opt = "--odometry" if odometry is not None else "--retrievals" if retrievals is not None else "--baseline"
            raise ConfigError(opt, "replays a recording; live sensors cannot use it", hint=f"drop {opt}")
    elif mavlink_in is not None:
        raise ConfigError("--mavlink-in", "only used with --live-camera", hint="drop it, or add --live-camera DEV")
    elif bag is None:
        extra = [k for k, v in bag_opts.items() if v is not None]
        if extra:
            raise ConfigError(extra[0], "only used with --bag", hint="drop it, or replay a bag with --bag FILE")
    elif image_topic is None or imu_topic is None:
        raise ConfigError("--image-topic" if image_topic is None else "--imu-topic", "required with --bag",
                          hint="name the bag's camera and IMU topics (see `foundloc doctor` or the bag's info)")
    if pack is not None and packs is not None:
        raise ConfigError("--pack/--packs", "give either --pack PACK or --packs DIR, not both")
    if (prior_lat is None) != (prior_lon is None):
        raise ConfigError("--prior-lat/--prior-lon", "give both or neither")
    prior = (prior_lat, prior_lon) if prior_lat is not None and prior_lon is not None else None
    if prior is not None and packs is None:
        raise ConfigError("--prior-lat/--prior-lon", "only used with --packs", hint="drop them, or use --packs DIR")
    if probe_s <= 0:
        raise ConfigError("--probe-s", f"must be positive, got {probe_s}")
    from runtime.pack import store

    candidates = store.packs_to_try(pack, packs, prior)
    if retrievals is not None and len(candidates) > 1:
        raise ConfigError("--retrievals", "tile ids belong to one pack; with --packs several packs are candidates",
                          hint="use --pack PACK with --retrievals")
    covering = [p.path for p in store.packs_covering(packs, prior[0], prior[1])] if prior and packs else []
    if retrievals is not None and baseline is Baseline.VIO_IP:
        raise ConfigError("--retrievals", "the vio-ip baseline uses no retrievals", hint="drop one of the two")
    conf = build_conf(baseline, realtime=realtime, speed=speed, sync_vpr=sync_vpr, top_k=top_k,
                      keyframe_every_m=keyframe_every_m, keyframe_every_s=keyframe_every_s,
                      vio_preset=vio_preset, max_frames=max_frames)
    if max_duration_s is not None:
        if not max_duration_s > 0:
            raise ConfigError("--max-duration-s", f"must be positive, got {max_duration_s}")
        conf = replace(conf, max_duration_s=float(max_duration_s))
    if onnx is not None:
        if retrievals is not None or baseline is Baseline.VIO_IP:
            raise ConfigError("--onnx", "describes keyframes for VPR, which this run does not do",
                              hint="drop --onnx (or --retrievals / --baseline vio-ip)")
        if not onnx.is_file():
            raise ConfigError("--onnx", f"{onnx}: no such ONNX model", hint="write one with `mapbuild export-onnx`")
        conf = replace(conf, onnx_model=str(onnx))  # checked against the pack's extractor when the pack opens
    bag_meta: dict[str, Any] = {}
    spec = SourceSpec(flight=flight)
    if bag is not None:
        from runtime.sources.bag import BagTopics

        assert image_topic is not None and imu_topic is not None
        topics = BagTopics(image_topic, imu_topic, range_topic, baro_topic, heading_topic, gnss_topic)
        # streamed as it is read; the NavSatFix truth (if any) goes to OUT/truth for eval, never to the localizer
        spec = SourceSpec(bag=bag, image_topic=image_topic, imu_topic=imu_topic, range_topic=range_topic,
                          baro_topic=baro_topic, heading_topic=heading_topic, gnss_topic=gnss_topic, camera=camera,
                          imu_yaml=imu_yaml, include_ground_truth=gnss_topic is not None)
        bag_meta = {"bag": {"path": str(bag), "topics": {k.value: v for k, v in topics.by_stream().items()},
                            "streamed": True}}
    elif live_camera is not None:
        spec = SourceSpec(camera_device=live_camera, mavlink=mavlink_in, camera=camera, imu_yaml=imu_yaml)
    done = out / RUN_JSON
    # with an autopilot attached, or on live sensors, always fly
    if done.is_file() and not overwrite and mavlink is None and live_camera is None:
        try:
            prev = json.loads(done.read_text(encoding="utf-8"))
        except json.JSONDecodeError:
            prev = {}
        same_inputs = prev.get("retrievals") == (str(retrievals) if retrievals else None) and \
            prev.get("odometry_replay") == (str(odometry) if odometry else None) and \
            (prev.get("pack_selection") or {}).get("candidates") == [str(p) for p in candidates] and \
            (prev.get("pack_selection") or {}).get("prior_lat_lon") == (list(prior) if prior else None) and \
            prev.get("source") == spec.describe()
        if prev.get("complete") and prev.get("config") == to_dict(conf) and same_inputs:
            typer.echo(f"{out}: already localized with this configuration (use --overwrite to redo)")
            return
    say = (lambda s: None) if quiet else (lambda s: typer.echo(s, err=True))
    if live_camera is not None and (out / TRAJECTORY_CSV).is_file() and not overwrite:
        # a restart on the drone (systemd Restart=) must not truncate the trajectory flown so far
        kept = out.with_name(f"{out.name}.{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}")
        out.rename(kept)
        typer.echo(f"foundloc run: the previous live run in {out} was kept as {kept}", err=True)
    odo = RecordedOdometry(odometry) if odometry is not None else None
    chosen, selection = choose_pack(conf, candidates, flight if flight is not None else spec, out, prior=prior,
                                    covering=covering, probe_s=probe_s, odometry=odo, say=say)
    if packs is not None:
        typer.echo(f"pack: {chosen.name} (chosen by {selection['method']} among {len(candidates)} in {packs})",
                   err=True)
    say(f"foundloc run: {spec.path} on {chosen} ({baseline.value})")
    sinks: list[Callable[[TrajectoryRow], object]] = []
    link = None
    if mavlink is not None:
        from runtime.mavlink_out import MavlinkOutput

        link = MavlinkOutput(mavlink, mavlink_mode, mavlink_rate)
        mav = link

        def to_autopilot(r: TrajectoryRow) -> object:
            return mav.send(r.t_ns, r.lat, r.lon, None, r.std_e, r.std_n, r.status)

        sinks.append(to_autopilot)
    try:
        with _stop_on_sigterm(spec.live) as stop:
            doc = run_pipeline(conf, RunInputs(chosen, flight, out, retrievals, source=spec), progress=say,
                               odometry=odo, sinks=sinks, meta={"pack_selection": selection, **bag_meta}, stop=stop)
    finally:
        if link is not None:
            link.close()
    if link is not None:
        typer.echo(f"mavlink {mavlink}: {link.counts}")
    rtf = doc.get("real_time_factor")
    ff = doc.get("first_fix_s")
    lat = doc["timings"].get("frame_latency", {})
    typer.echo(
        f"{out}: {doc['counts']['frames']} frames, first fix "
        f"{'never' if ff is None else f'{ff:.1f} s'}, real-time factor {rtf:.2f}, "
        f"frame latency p50 {lat.get('p50_ms', float('nan')):.1f} ms p99 {lat.get('p99_ms', float('nan')):.1f} ms"
    )
