"""``mapbuild inspect``: summary of a map pack, optionally a preview image of its tile grid."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from mapbuild.errors import OutputError
from runtime.cli_common import error_boundary
from runtime.pack import MapPack
from runtime.pack import format as fmt


def dir_size(path: Path) -> int:
    if path.is_file():
        return path.stat().st_size
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def covered_area_m2(pack: MapPack) -> float:
    """Area covered by the union of the tiles (rasterised at footprint/20)."""
    g, t = pack.grid, pack.tiles
    if len(t) == 0:
        return 0.0
    b = t.bounds
    extent = max(b[:, 2].max() - b[:, 0].min(), b[:, 3].max() - b[:, 1].min())
    res = max(min(g.footprint_m, g.stride_m) / 20.0, extent / 4000.0)  # at most 4000 x 4000 cells
    x0, y1 = b[:, 0].min(), b[:, 3].max()
    w = int(np.ceil((b[:, 2].max() - x0) / res))
    h = int(np.ceil((y1 - b[:, 1].min()) / res))
    mask = np.zeros((h, w), bool)
    for mn_e, mn_n, mx_e, mx_n in b:
        c0, c1 = int(round((mn_e - x0) / res)), int(round((mx_e - x0) / res))
        r0, r1 = int(round((y1 - mx_n) / res)), int(round((y1 - mn_n) / res))
        mask[r0:r1, c0:c1] = True
    return float(mask.sum()) * res * res


def summary(pack: MapPack) -> dict[str, Any]:
    m, g = pack.manifest, pack.grid
    b = pack.bounds
    tile_stage = m["stages"].get(fmt.TILE_STAGE, {})
    parts = {
        "manifest": dir_size(pack.path / fmt.MANIFEST_NAME),
        "table": dir_size(pack.path / fmt.TABLE_NAME),
        "arrays": dir_size(pack.path / fmt.ARRAYS_NAME),
        "blobs": dir_size(pack.path / fmt.BLOBS_DIR) if (pack.path / fmt.BLOBS_DIR).exists() else 0,
    }
    return {
        "path": str(pack.path),
        "pack_id": pack.pack_id,
        "schema_version": pack.schema_version,
        "created": m["created"],
        "updated": m["updated"],
        "tool": m["tool"],
        "crs": {"epsg": m["crs"]["epsg"], "name": m["crs"].get("name", "")},
        "grid": g.to_dict(),
        "n_tiles": pack.n_tiles,
        "skipped": {k: tile_stage.get("summary", {}).get(k) for k in ("skipped_invalid", "skipped_outside")},
        "bounds": {"pack_crs": list(b), "wgs84": list(pack.bounds_wgs84)},
        "map_area_km2": (b[2] - b[0]) * (b[3] - b[1]) / 1e6,
        "map_accuracy_m": m.get("map_accuracy_m"),
        "tiles_area_km2": covered_area_m2(pack) / 1e6,
        "sources": [
            {"name": s["name"], "size": s["size"], "bands": s.get("bands"), "bands_used": s.get("bands_used")}
            for s in m["sources"]
        ],
        "stages": {k: {"completed": v["completed"], "config": v["config"]} for k, v in m["stages"].items()},
        "arrays": {
            k: {
                "shape": v["shape"],
                "dtype": v["dtype"],
                "stage": v["stage"],
                "bytes": dir_size(pack.path / fmt.ARRAYS_NAME / k),
            }
            for k, v in m["arrays"].items()
        },
        "blobs": {k: {"size": v["size"], "stage": v["stage"]} for k, v in m["blobs"].items()},
        "sizes": {**parts, "total": sum(parts.values())},
    }


def _mb(n: int) -> str:
    return f"{n / 1e6:.2f} MB"


def describe_bands(count: int | None, used: dict[str, Any] | None) -> str:
    """One line saying which source bands the tiler took as colour and where validity came from."""
    if not used:
        return "not recorded (pack made before the tiler recorded its bands)"
    rgb = used["rgb"]
    colour = f"grey from band {rgb[0]}" if len(set(rgb)) == 1 else "RGB from bands " + ",".join(map(str, rgb))
    mask = {
        "alpha": f"validity from alpha band {used.get('alpha')}",
        "nodata": f"validity from no-data value {used.get('nodata'):g}" if used.get("nodata") is not None else "",
        "internal": "validity from the file's mask band",
        "none": "every pixel valid (no alpha, no-data or mask)",
    }.get(used.get("mask", ""), "") or "validity from GDAL's per-band masks"
    ignored = used.get("ignored") or []
    extra = f"; band{'s' if len(ignored) > 1 else ''} {','.join(map(str, ignored))} ignored" if ignored else ""
    of = f" of {count}" if count else ""
    return f"{colour}{of}; {mask}{extra}"


def format_summary(s: dict[str, Any]) -> str:
    g, b = s["grid"], s["bounds"]
    lines = [
        f"pack      {s['path']}",
        f"id        {s['pack_id']}  (format {s['schema_version']}, {s['tool']['name']} {s['tool']['version']})",
        f"created   {s['created']}  updated {s['updated']}",
        f"crs       EPSG:{s['crs']['epsg']}  {s['crs']['name']}",
        f"grid      stride {g['stride_m']:g} m, footprint {g['footprint_m']:g} m, {g['tile_px']} px "
        f"({g['gsd_m'] * 100:.1f} cm/px), {g['n_rows']} x {g['n_cols']} cells",
        f"tiles     {s['n_tiles']} (skipped: {s['skipped']['skipped_invalid']} below --min-valid, "
        f"{s['skipped']['skipped_outside']} outside the map)",
        f"area      map {s['map_area_km2']:.4f} km2, covered by tiles {s['tiles_area_km2']:.4f} km2",
        "bounds    E {:.1f}..{:.1f}  N {:.1f}..{:.1f}".format(
            b["pack_crs"][0], b["pack_crs"][2], b["pack_crs"][1], b["pack_crs"][3]
        ),
        "          lon {:.6f}..{:.6f}  lat {:.6f}..{:.6f}".format(
            b["wgs84"][0], b["wgs84"][2], b["wgs84"][1], b["wgs84"][3]
        ),
        "accuracy  " + ("not declared (--map-accuracy-m)" if s.get("map_accuracy_m") is None
                        else f"{s['map_accuracy_m']:g} m, 1-sigma per axis"),
        "sources   " + ", ".join(f"{x['name']} ({_mb(x['size'])})" for x in s["sources"]),
        *(f"  bands   {x['name']}: {describe_bands(x.get('bands'), x.get('bands_used'))}" for x in s["sources"]),
        "stages",
    ]
    for name, st in s["stages"].items():
        lines.append(f"  {name:<10} {st['completed']}  {json.dumps(st['config'], sort_keys=True)}")
    lines.append("arrays")
    for name, a in s["arrays"].items():
        lines.append(f"  {name:<22} {a['dtype']:<8} {str(a['shape']):<24} {_mb(a['bytes']):>10}  [{a['stage']}]")
    if s["blobs"]:
        lines.append("blobs")
        for name, bl in s["blobs"].items():
            lines.append(f"  {name:<22} {_mb(bl['size']):>10}  [{bl['stage']}]")
    z = s["sizes"]
    lines.append(
        f"size      {_mb(z['total'])} (table {_mb(z['table'])}, arrays {_mb(z['arrays'])}, blobs {_mb(z['blobs'])})"
    )
    return "\n".join(lines)


def draw_preview(pack: MapPack, out: Path) -> None:
    """The tile grid over the downsampled map image, saved as ``out`` (PNG)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PatchCollection
    from matplotlib.patches import Rectangle

    img, (a, _b, c, _d, e, f) = pack.preview()
    h, w = img.shape[:2]
    extent = (c, c + a * w, f + e * h, f)
    fig, ax = plt.subplots(figsize=(8, 8 * h / max(w, 1) + 0.5), dpi=120)
    ax.imshow(img, extent=extent, interpolation="antialiased")
    t = pack.tiles
    rects = [Rectangle((bx[0], bx[1]), bx[2] - bx[0], bx[3] - bx[1]) for bx in t.bounds]
    ax.add_collection(PatchCollection(rects, facecolor="none", edgecolor="yellow", linewidth=0.6, alpha=0.7))
    ax.scatter(t.easting, t.northing, s=6, c=t.valid_fraction, cmap="viridis", vmin=0, vmax=1, zorder=3)
    if len(t) <= 200:
        for i in range(len(t)):
            ax.annotate(str(i), (t.easting[i], t.northing[i]), fontsize=6, color="white", ha="center", va="bottom")
    ax.set_title(f"{pack.name}: {pack.n_tiles} tiles, {pack.grid.footprint_m:g} m every {pack.grid.stride_m:g} m")
    ax.set_xlabel(f"easting (m, {pack.crs.to_string()})")
    ax.set_ylabel("northing (m)")
    ax.ticklabel_format(useOffset=False, style="plain")
    fig.tight_layout()
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(out)
    except OSError as exc:
        raise OutputError(out, f"cannot write the preview ({exc.strerror})", hint="choose another --preview") from None
    finally:
        plt.close(fig)


@error_boundary
def inspect(
    pack: Annotated[Path, typer.Argument(help="Map pack directory (NAME.fpack).")],
    preview: Annotated[
        Path | None, typer.Option("--preview", help="Also draw the tile grid over the map into this PNG.")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print the summary as JSON.")] = False,
) -> None:
    """Summarise a map pack: tiles, area, CRS, bounds, stages, sizes."""
    p = MapPack.open(pack, verify=True)
    s = summary(p)
    typer.echo(json.dumps(s, indent=2) if as_json else format_summary(s))
    if preview is not None:
        draw_preview(p, preview)
        if not as_json:
            typer.echo(f"preview   {preview}")
