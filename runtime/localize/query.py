"""The keyframe query of the VPR path: keyframe -> top-K tiles (FoundLoc, He et al. 2023, Sec. III-B), plus
the sub-tile registration of the keyframe against the best tiles (beyond the paper).

:func:`make_query` builds the function the VPR worker (:mod:`.worker`) calls with a :class:`QueryJob`; it
returns a typed :class:`QueryResult`: the candidates, where the heading came from, how the region search
answered and, when registration ran, its :class:`RegistrationOutcome`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from runtime.frames import rot_z
from runtime.localize.conf import PipelineConf, RunConf, VprRunConf
from runtime.localize.fusion import Baseline, Fusion, HeadingSource
from runtime.pack.format import TILE_IMAGES
from runtime.timing import StageClock
from runtime.types import F64, FixStatus

if TYPE_CHECKING:
    from runtime.localize.strip import StripMatch
    from runtime.vpr.large import RegionResult


@dataclass(frozen=True)
class QueryJob:
    """What the VPR worker needs from a keyframe."""

    t_ns: int
    frame_index: int
    image: NDArray[np.uint8]
    R_odom_body: F64
    p_odom: F64
    agl_m: float | None
    yaw_map_body: float | None  # from the fusion's query heading (Fusion.query_heading); None before one is known
    compass_deg: float | None
    heading_source: HeadingSource = HeadingSource.ALIGNMENT  # where yaw_map_body came from
    prior: tuple[F64, F64] | None = None  # fused (en, cov) after a trusted alignment: region search first
    compass_offset_deg: float = 0.0  # added to the compass heading (a probe past a compass bias)
    odom_epoch: int = 0  # VIO resets so far: the odometry frame p_odom and R_odom_body are in


@dataclass(frozen=True)
class RegistrationOutcome:
    """The sub-tile registration of a keyframe (:func:`runtime.localize.registration.register`)."""

    ok: bool
    reason: str | None  # why it was refused (RegistrationFailure value), None when ok
    inliers: int
    heading_correction_deg: float  # true heading minus the one the query assumed (compass degrees)
    en_map: F64 | None = None  # the camera's ground position when ok
    cov_en: F64 | None = None

    @property
    def fix(self) -> tuple[F64, F64] | None:
        """``(en, cov)`` for the fusion, when accepted."""
        if not self.ok or self.en_map is None or self.cov_en is None:
            return None
        return self.en_map, self.cov_en


@dataclass(frozen=True)
class QueryResult:
    tile_ids: NDArray[np.int64]
    scores: F64
    en_map: F64  # (K, 2)
    heading_source: HeadingSource | None = None  # None: a query function that does not say
    yaw_map_body: float | None = None  # the heading the keyframe was orthorectified with (the best of a search)
    agl_m: float | None = None
    region: dict[str, Any] | None = None  # SearchOutcome.record(): how the region search answered
    registration: RegistrationOutcome | None = None  # None: not attempted
    strip: StripMatch | None = None  # the match of the strip this keyframe ends (None: none was due)
    strip_search: str | None = None  # how strip matching searches the map (StripTracker.search)
    # (cpu_s, wall_s) per stage of the query (runtime.timing.StageClock): what the profile of a run sums
    stages: dict[str, tuple[float, float]] = field(default_factory=dict)

    @property
    def registered(self) -> tuple[F64, F64] | None:
        return None if self.registration is None else self.registration.fix

    @property
    def extra(self) -> dict[str, Any]:
        """The query's diagnostics in their JSON form."""
        d: dict[str, Any] = {"heading_source": None if self.heading_source is None else self.heading_source.value,
                             "yaw_map_body": self.yaw_map_body, "agl_m": self.agl_m, "region": self.region}
        if self.registration is not None:
            r = self.registration
            d["registration"] = {"ok": r.ok, "reason": r.reason, "inliers": r.inliers,
                                 "heading_correction_deg": r.heading_correction_deg}
        if self.strip is not None:
            d["strip"] = self.strip.record()
        return d


def can_register(pack: Any) -> bool:
    """Sub-tile registration needs the full-resolution tile images, which ``mapbuild export --onboard`` drops."""
    return bool(pack.has_array(TILE_IMAGES))


def search_prior(fusion: Fusion | None) -> tuple[F64, F64] | None:
    """The fused position and covariance for a keyframe's region search, once a trusted alignment anchors the
    filter (status ``aligned``); ``None`` before, while lost, and for baselines without a filter."""
    if fusion is None or fusion.ekf is None or fusion.status is not FixStatus.ALIGNED:
        return None
    return fusion.ekf.x[:2].copy(), fusion.ekf.P[:2, :2].copy()


def registration_yaw_map_odom(result: QueryResult, R_odom_body: F64) -> float | None:
    """Map yaw of the odom frame implied by an accepted registration of a keyframe: the heading the query was
    orthorectified with, corrected by the registration (true heading = assumed + correction, in compass
    degrees, so the map yaw decreases by it), minus the keyframe's odom yaw."""
    reg, yaw_used = result.registration, result.yaw_map_body
    if reg is None or not reg.ok or yaw_used is None or not math.isfinite(float(reg.heading_correction_deg)):
        return None
    yaw_map_body = float(yaw_used) - math.radians(float(reg.heading_correction_deg))
    yaw_odom_body = math.atan2(R_odom_body[1, 0], R_odom_body[0, 0])
    return math.atan2(math.sin(yaw_map_body - yaw_odom_body), math.cos(yaw_map_body - yaw_odom_body))


def grid_yaw_offset(pack: Any, lat: float, lon: float) -> float:
    """Map-grid yaw of true north minus pi/2 (the grid convergence, radians)."""
    e0, n0 = pack.from_lonlat(lon, lat)
    e1, n1 = pack.from_lonlat(lon, lat + 1e-3)
    return math.atan2(float(n1) - float(n0), float(e1) - float(e0)) - math.pi / 2


def _scalar(x: Any) -> float:
    return float(np.asarray(x).reshape(-1)[0])


def pack_convergence(pack: Any) -> float:
    """:func:`grid_yaw_offset` at the pack's centre (0 for a pack without geodetic conversion)."""
    if pack is None or not hasattr(pack, "bounds"):
        return 0.0
    e0, n0, e1, n1 = pack.bounds
    lon_c, lat_c = pack.to_lonlat((e0 + e1) / 2, (n0 + n1) / 2)
    return grid_yaw_offset(pack, _scalar(lat_c), _scalar(lon_c))


def compass_yaw_map_odom(compass_deg: float, R_odom_body: F64, convergence: float) -> float:
    """Map yaw of the odom frame a compass heading (degrees clockwise from north) implies at a keyframe."""
    yaw_map_body = math.pi / 2 - math.radians(float(compass_deg)) + convergence
    return yaw_map_body - math.atan2(R_odom_body[1, 0], R_odom_body[0, 0])


def make_query(pack: Any, flight: Any, conf: PipelineConf | RunConf) -> Callable[[QueryJob], QueryResult]:
    """Keyframe -> top-K tiles with :class:`runtime.vpr.retrieval.Retriever`.

    The keyframe is orthorectified to a north-up view at the pack's ground resolution, centred on the point
    below the camera (so a matching tile's centre is the drone's position), with the VIO attitude (tilt)
    and the heading from, in order: the job's (the fusion's :meth:`Fusion.query_heading`), the compass, or
    a search: the whole-map screen's (:meth:`runtime.vpr.verify.Verifier.heading_search`, verified like a
    known heading), else, on a map too large to screen at once, VLAD over ``n_rotations`` headings keeping
    the one whose best match scores highest. With a known
    heading the VLAD shortlist is re-ranked by spatial verification (``conf.vpr.verify``,
    :mod:`runtime.vpr.verify`) before the best ``top_k`` go on. With a fused
    prior in the job (after a trusted alignment) the tiles near it are searched first (``conf.region``,
    :class:`runtime.vpr.large.RegionSearch`); ``QueryResult.region`` says how each query was answered.
    ``conf.onnx_model`` describes with that ONNX export instead of torch (refused unless it is the pack's
    extractor). ``conf``: the pipeline configuration, or the whole run configuration (its ``vpr`` section,
    :class:`runtime.localize.conf.VprRunConf`, tunes the pack's extractor and index).
    """
    from runtime.vpr.large import RegionSearch
    from runtime.vpr.retrieval import Retriever

    vpr = conf.vpr if isinstance(conf, RunConf) else VprRunConf()
    conf = conf.pipeline if isinstance(conf, RunConf) else conf
    onnx = None
    if conf.onnx_model is not None:
        from runtime.features.onnx_backend import open_for_pack

        onnx = open_for_pack(conf.onnx_model, pack)
    retriever = Retriever.from_pack(pack, extractor=onnx, threads=vpr.threads, exact=vpr.exact_index,
                                    verify=vpr.verify, memory_mb=vpr.memory_mb)
    region = RegionSearch(retriever.index, pack.grid, pack.tiles, conf.region)
    use_reg = conf.registration and conf.baseline is Baseline.FULL and can_register(pack)
    n_rot = max(1, int(retriever.conf.query.n_rotations))
    convergence = pack_convergence(pack)

    searches = retriever.verifier.searches_heading
    strips = _strip_tracker(pack, flight, conf)

    def query(job: QueryJob) -> QueryResult:
        clock = StageClock()
        yaws, source = _headings(job, convergence, n_rot, searches)
        if source is HeadingSource.SEARCH and searches:
            # the whole-map screen finds the heading: one view, turned (cheap), instead of a ViT pass per heading
            with clock("heading_search"):
                turn = retriever.verifier.heading_search(_views(retriever, job, [0.0], flight.camera)[0])
            if turn is not None:  # turned clockwise by angle_deg: a heading that much larger, a smaller yaw
                yaws = [-math.radians(turn.angle_deg)]
        with clock("prepare"):
            views = _views(retriever, job, yaws, flight.camera)
        desc = retriever.describe(list(views), clock)
        known = len(views) == 1  # a heading was given (not a heading search): the shortlist is verified
        # the whole map unless the prior's region answers
        with clock("search"):
            found: RegionResult = region.search(desc, retriever.shortlist(conf.top_k, known), job.prior)
        best, tid, sc = found.row, found.ids, found.scores.astype(float)
        if known:
            tid, sc, _ = retriever.verified(views[best], tid, sc, conf.top_k, clock)
        en = np.stack([pack.tiles.easting[tid], pack.tiles.northing[tid]], axis=1).astype(float)
        reg = None
        if use_reg and job.agl_m:
            with clock("register"):
                reg = _register(pack, views[best], tid, en, sc, conf)
        strip = None
        if strips is not None:
            with clock("strip"):
                strip = _strip(strips, job)
        return QueryResult(tid, sc, en, source, yaws[best], job.agl_m, found.record(), reg, strip,
                           None if strips is None else strips.search, clock.stages)

    return query


def _strip_tracker(pack: Any, flight: Any, conf: PipelineConf) -> Any:
    """The run's strip matching (:mod:`runtime.localize.strip`; FULL with the pack's overview only)."""
    from runtime.localize.strip import StripTracker

    if not conf.strip.enabled or conf.baseline is not Baseline.FULL or not can_register(pack):
        return None
    return StripTracker(pack, flight.camera, conf.strip)


def _strip(strips: Any, job: QueryJob) -> StripMatch | None:
    """The keyframe joins the strip; the search narrows around the alignment's yaw once the fix is trusted."""
    aligned = None
    if job.prior is not None and job.yaw_map_body is not None and job.heading_source is HeadingSource.ALIGNMENT:
        aligned = job.yaw_map_body - math.atan2(job.R_odom_body[1, 0], job.R_odom_body[0, 0])
    m: StripMatch | None = strips.on_keyframe(job.t_ns, job.image, job.R_odom_body, job.p_odom, job.agl_m,
                                              job.odom_epoch, aligned)
    return m


def _headings(job: QueryJob, convergence: float, n_rot: int, searches: bool = False
              ) -> tuple[list[float], HeadingSource]:
    """The yaws to orthorectify the keyframe with and where they came from. A compass probe (the compass has
    stopped registering) becomes a heading search where the whole-map screen can search (``searches``): it
    tries every heading, a probe one offset."""
    if job.yaw_map_body is not None:
        return [job.yaw_map_body], job.heading_source
    if job.compass_deg is not None and not (job.compass_offset_deg and searches):
        source = HeadingSource.COMPASS_PROBE if job.compass_offset_deg else HeadingSource.COMPASS
        return [math.pi / 2 - math.radians(job.compass_deg + job.compass_offset_deg) + convergence], source
    return [2 * math.pi * i / n_rot for i in range(n_rot)], HeadingSource.SEARCH


def _views(retriever: Any, job: QueryJob, yaws: list[float], camera: Any) -> list[Any]:
    """The keyframe orthorectified north-up at each heading (the VIO tilt with its arbitrary yaw removed)."""
    from runtime.vpr.prepare import ViewCentre

    R = job.R_odom_body
    R_level = rot_z(-math.atan2(R[1, 0], R[0, 0])) @ R
    R_body_cam = camera.T_body_cam_matrix[:3, :3]
    agl = job.agl_m
    return [retriever.prepare(job.image, camera=camera if agl else None, agl_m=agl,
                              R_world_cam=rot_z(y) @ R_level @ R_body_cam, centre=ViewCentre.NADIR) for y in yaws]


def _register(pack: Any, view: Any, tid: NDArray[np.int64], en: F64, scores: F64,
              conf: PipelineConf) -> RegistrationOutcome | None:
    """Sub-tile registration (:mod:`runtime.localize.registration`) of the keyframe view against the kept
    cluster's best tile and its neighbours; None when the candidates keep no cluster."""
    from runtime.localize.filtering import filter_candidates
    from runtime.localize.registration import reference_from_tiles, register

    obs = filter_candidates(en, scores, float(pack.grid.stride_m), conf.fusion.filter)
    if obs is None or len(tid) == 0:
        return None
    anchor = int(np.argmax(obs.keep))
    e, n = float(en[anchor, 0]), float(en[anchor, 1])
    near = [int(i) for i in pack.tiles_within(e, n, 1.5 * float(pack.grid.stride_m))]
    ids = [int(tid[anchor])] + [i for i in near if i != int(tid[anchor])]
    t = pack.tiles
    ref = reference_from_tiles(list(pack.tile_images(ids)), np.stack([t.easting[ids], t.northing[ids]], axis=1),
                               float(pack.grid.gsd_m))
    res = register(view.image, ref, query_valid=view.valid, query_m_per_px=view.m_per_px,
                   nadir_offset_en_m=view.centre_offset_en_m)
    ok = bool(res.ok)
    return RegistrationOutcome(ok, res.reason.value if res.reason else None, int(res.n_inliers),
                               float(res.heading_correction_deg),
                               np.asarray(res.en_map, float) if ok else None,
                               np.asarray(res.cov_en, float) if ok else None)
