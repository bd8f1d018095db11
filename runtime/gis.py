"""GIS copies of ``trajectory.csv``: ``trajectory.geojson`` (RFC 7946) and ``trajectory.gpx`` (GPX 1.1).

``foundloc run`` makes them from the CSV when it finishes (:func:`write_gis`); ``python -m runtime.gis OUT...``
makes them for any run folder, e.g. a killed run's, whose CSV is complete up to the kill. The CSV stays the
record; these are views of it for QGIS and other GIS tools.

The track is cut into segments where the status changes, so a GIS can style it by status. Every row with
a finite position is one vertex, in time order; segments share no vertex.

- GeoJSON: a ``FeatureCollection`` with one ``Feature`` per segment, a ``LineString`` of ``[longitude,
  latitude]`` positions (WGS84, as RFC 7946 requires), or a ``Point`` for a segment of one row. Properties:
  ``segment`` (0, 1, ...), ``status``, ``t_start`` / ``t_end`` (ISO 8601 UTC), ``t_start_ns`` / ``t_end_ns``,
  ``n_points``, and per-row lists in the order of the coordinates: ``timestamp_ns``, ``std_e``, ``std_n``,
  ``hpl_m`` (``null`` where a row has none).
- GPX: one ``<trk>``, one ``<trkseg>`` per segment (its status in the segment's ``<extensions>``), one
  ``<trkpt lat lon>`` per row with ``<time>`` (UTC, microseconds), ``<fix>`` (``2d`` for an ``aligned`` row:
  a horizontal position; ``none`` otherwise, as the MAVLink output reports no fix), ``<hdop>`` (the radial
  1-sigma std / 5 m, the MAVLink output's HDOP) and ``<extensions>`` with ``status``, ``std_e``, ``std_n``
  and ``hpl_m`` (when the row has one) in the :data:`GPX_EXT_NS` namespace.

Times are the CSV's ``timestamp_ns`` read as Unix time: a sensor clock counting from boot shows as 1970.
Both files are written to a temporary name and renamed, so a reader never sees half a file.
"""

from __future__ import annotations

import json
import math
import os
import sys
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Any, TextIO
from xml.sax.saxutils import escape

from runtime.errors import FlightFormatError
from runtime.output import TRAJECTORY_CSV, Trajectory, read_trajectory
from runtime.types import FixStatus

TRAJECTORY_GEOJSON = "trajectory.geojson"
TRAJECTORY_GPX = "trajectory.gpx"
GPX_NS = "http://www.topografix.com/GPX/1/1"
GPX_EXT_NS = "urn:foundloc:gpx:trajectory:1"
UERE_M = 5.0  # as runtime.mavlink_out's default, so the GPX's hdop is the one the autopilot is sent
_EPOCH = datetime(1970, 1, 1, tzinfo=timezone.utc)


@dataclass(frozen=True)
class Segment:
    """Consecutive rows (indices into the trajectory) of one status."""

    status: FixStatus
    rows: list[int]


def iso_utc(t_ns: int) -> str:
    """ISO 8601 UTC time of a Unix timestamp in ns, to the microsecond (integer arithmetic: exact)."""
    t = _EPOCH + timedelta(microseconds=int(t_ns) // 1000)
    return t.strftime("%Y-%m-%dT%H:%M:%S.%fZ")


def segments(tr: Trajectory) -> list[Segment]:
    """Rows with a finite position, cut where the status changes."""
    out: list[Segment] = []
    for i, st in enumerate(tr.status):
        if not (math.isfinite(tr.lat[i]) and math.isfinite(tr.lon[i])):
            continue  # no position to draw
        if out and out[-1].status is st:
            out[-1].rows.append(i)
        else:
            out.append(Segment(st, [i]))
    return out


def write_gis(out_dir: Path) -> tuple[Path, Path]:
    """Write ``trajectory.geojson`` and ``trajectory.gpx`` beside ``out_dir/trajectory.csv``; their paths."""
    tr = read_trajectory(out_dir / TRAJECTORY_CSV)
    segs = segments(tr)
    geojson = _atomic_write(out_dir / TRAJECTORY_GEOJSON, lambda f: write_geojson(f, tr, segs))
    gpx = _atomic_write(out_dir / TRAJECTORY_GPX, lambda f: write_gpx(f, tr, segs, name=out_dir.resolve().name))
    return geojson, gpx


def write_geojson(f: TextIO, tr: Trajectory, segs: list[Segment]) -> None:
    doc = {"type": "FeatureCollection", "features": [_feature(tr, k, s) for k, s in enumerate(segs)]}
    json.dump(doc, f, allow_nan=False, separators=(",", ":"))  # NaN is not JSON: every value is checked
    f.write("\n")


def _feature(tr: Trajectory, k: int, s: Segment) -> dict[str, Any]:
    coords = [[float(tr.lon[i]), float(tr.lat[i])] for i in s.rows]
    geometry = {"type": "LineString", "coordinates": coords} if len(coords) > 1 else \
        {"type": "Point", "coordinates": coords[0]}  # a LineString needs two positions
    t0, t1 = int(tr.t_ns[s.rows[0]]), int(tr.t_ns[s.rows[-1]])
    props = {"segment": k, "status": s.status.value, "t_start": iso_utc(t0), "t_end": iso_utc(t1),
             "t_start_ns": t0, "t_end_ns": t1, "n_points": len(s.rows),
             "timestamp_ns": [int(tr.t_ns[i]) for i in s.rows],
             "std_e": [_finite(tr.std[i, 0]) for i in s.rows], "std_n": [_finite(tr.std[i, 1]) for i in s.rows],
             "hpl_m": [_finite(tr.hpl_m[i]) for i in s.rows]}
    return {"type": "Feature", "geometry": geometry, "properties": props}


def _finite(v: float) -> float | None:
    return float(v) if math.isfinite(v) else None


def write_gpx(f: TextIO, tr: Trajectory, segs: list[Segment], *, name: str = "trajectory") -> None:
    """GPX 1.1 in the schema's element order (trk: name, src, trkseg; trkpt: time, fix, hdop, extensions)."""
    f.write('<?xml version="1.0" encoding="UTF-8"?>\n'
            f'<gpx version="1.1" creator="foundloc" xmlns="{GPX_NS}" xmlns:fl="{GPX_EXT_NS}"'
            ' xmlns:xsi="http://www.w3.org/2001/XMLSchema-instance"'
            f' xsi:schemaLocation="{GPX_NS} http://www.topografix.com/GPX/1/1/gpx.xsd">\n'
            f"<trk><name>{escape(name)}</name><src>foundloc</src>\n")
    for s in segs:
        f.write("<trkseg>\n")
        f.writelines(_trkpt(tr, i) for i in s.rows)
        f.write(f"<extensions><fl:status>{s.status.value}</fl:status></extensions></trkseg>\n")
    f.write("</trk>\n</gpx>\n")


def _trkpt(tr: Trajectory, i: int) -> str:
    st = tr.status[i]
    std_e, std_n, hpl = float(tr.std[i, 0]), float(tr.std[i, 1]), float(tr.hpl_m[i])
    hdop = math.hypot(std_e, std_n) / UERE_M
    values = (("std_e", std_e), ("std_n", std_n), ("hpl_m", hpl))
    ext = "".join(f"<fl:{key}>{v:.3f}</fl:{key}>" for key, v in values if math.isfinite(v))
    return (f'<trkpt lat="{tr.lat[i]:.9f}" lon="{tr.lon[i]:.9f}"><time>{iso_utc(int(tr.t_ns[i]))}</time>'
            f"<fix>{'2d' if st is FixStatus.ALIGNED else 'none'}</fix>"
            + (f"<hdop>{hdop:.3f}</hdop>" if math.isfinite(hdop) else "")
            + f"<extensions><fl:status>{st.value}</fl:status>{ext}</extensions></trkpt>\n")


def _atomic_write(path: Path, write: Callable[[TextIO], None]) -> Path:
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, "w", encoding="utf-8", newline="\n") as f:
            write(f)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)
    return path


def main(argv: list[str] | None = None) -> None:
    """``python -m runtime.gis OUT [OUT...]``: the GIS copies of each run folder's ``trajectory.csv``."""
    dirs = sys.argv[1:] if argv is None else argv
    if not dirs:
        raise SystemExit("usage: python -m runtime.gis OUT [OUT...]  (output folders of `foundloc run`)")
    for out in dirs:
        try:
            paths = write_gis(Path(out))
        except FlightFormatError as exc:
            raise SystemExit(f"error: {exc}") from None
        print(*paths, sep="\n")


if __name__ == "__main__":
    main()
