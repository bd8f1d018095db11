"""Installed map packs on the drone: a packs directory holding ``NAME.fpack`` folders.

* :func:`install` (``foundloc pack install``) adds a pack from an archive or a pack folder, atomically and
  only after every hash checked out; :func:`remove` and :func:`installed_packs` manage the rest.
* :func:`candidate_packs` is what ``foundloc run --packs DIR`` uses to choose: the packs covering a rough
  prior position (nearest first), or, without a prior (kidnapped), every installed pack to try in turn.

The directory is ``--dir`` / ``--packs``, else ``$FOUNDLOC_PACKS``, else ``~/.local/share/foundloc/packs``.
"""

from __future__ import annotations

import os
import shutil
import uuid
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from runtime.errors import ConfigError, PackError, PackNotFoundError
from runtime.geo import from_lonlat
from runtime.pack import archive as arc
from runtime.pack import format as fmt
from runtime.pack.reader import read_manifest
from runtime.pack.validate import validate_pack

ENV_VAR = "FOUNDLOC_PACKS"


def default_packs_dir() -> Path:
    env = os.environ.get(ENV_VAR)
    return Path(env) if env else Path.home() / ".local" / "share" / "foundloc" / "packs"


@dataclass(frozen=True)
class InstalledPack:
    """What ``pack list`` shows and selection needs, read from the manifest alone (cheap)."""

    path: Path
    name: str
    pack_id: str
    created: str
    n_tiles: int
    bounds_wgs84: tuple[float, float, float, float]
    bounds: tuple[float, float, float, float]
    crs_epsg: int | None
    crs_wkt: str
    size_bytes: int
    extractor: str
    onboard: bool

    @property
    def short_id(self) -> str:
        return self.pack_id[:12]

    @property
    def area_km2(self) -> float:
        b = self.bounds
        return (b[2] - b[0]) * (b[3] - b[1]) / 1e6

    def en(self, lon: float, lat: float) -> tuple[float, float]:
        from pyproj import CRS

        crs = CRS.from_epsg(self.crs_epsg) if self.crs_epsg else CRS.from_wkt(self.crs_wkt)
        e, n = from_lonlat(crs, lon, lat)
        return float(e), float(n)

    def distance_m(self, lon: float, lat: float) -> float:
        """Distance from (lon, lat) to the pack's coverage rectangle (0 inside)."""
        e, n = self.en(lon, lat)
        b = self.bounds
        dx = max(b[0] - e, 0.0, e - b[2])
        dy = max(b[1] - n, 0.0, n - b[3])
        return float(np.hypot(dx, dy))


def extractor_of(manifest: dict[str, Any]) -> str:
    """The feature extractor a pack's descriptors were made with ("-" before any describe stage)."""
    for stage in manifest.get("stages", {}).values():
        cfg = stage.get("config", {})
        ex = cfg.get("extractor")
        if isinstance(ex, str):
            return ex
        if isinstance(ex, dict):
            return str(ex.get("name") or ex.get("model") or ex)
    return "-"


def _dir_size(path: Path) -> int:
    return sum(f.stat().st_size for f in path.rglob("*") if f.is_file())


def describe_installed(path: Path) -> InstalledPack:
    m = read_manifest(path)
    if m.get("complete") is not True:
        raise PackError(f"{path}: not a complete pack")
    b = m["bounds"]
    return InstalledPack(
        path=path,
        name=path.name.removesuffix(fmt.PACK_SUFFIX),
        pack_id=str(m["pack_id"]),
        created=str(m.get("created", "")),
        n_tiles=int(m.get("n_tiles", 0)),
        bounds_wgs84=tuple(float(v) for v in b["wgs84"]),  # type: ignore[arg-type]
        bounds=tuple(float(v) for v in b["pack_crs"]),  # type: ignore[arg-type]
        crs_epsg=m["crs"].get("epsg"),
        crs_wkt=m["crs"]["wkt"],
        size_bytes=_dir_size(path),
        extractor=extractor_of(m),
        onboard=bool(m.get("slimmed")),
    )


def installed_packs(packs_dir: Path | None = None) -> list[InstalledPack]:
    """Every complete pack in ``packs_dir`` (broken or partial folders are skipped), by name."""
    d = Path(packs_dir) if packs_dir is not None else default_packs_dir()
    if not d.is_dir():
        return []
    out = []
    for p in sorted(d.glob(f"*{fmt.PACK_SUFFIX}")):
        if p.name.startswith(".") or not p.is_dir():
            continue
        try:
            out.append(describe_installed(p))
        except (PackError, KeyError, TypeError, ValueError):
            continue
    return out


def packs_covering(packs_dir: Path | None, lat: float, lon: float, margin_m: float = 0.0) -> list[InstalledPack]:
    """Installed packs whose coverage contains (lat, lon) within ``margin_m``, nearest centre first."""
    hits = []
    for p in installed_packs(packs_dir):
        if p.distance_m(lon, lat) <= margin_m:
            e, n = p.en(lon, lat)
            b = p.bounds
            hits.append((float(np.hypot(e - (b[0] + b[2]) / 2, n - (b[1] + b[3]) / 2)), p))
    return [p for _, p in sorted(hits, key=lambda t: (t[0], t[1].name))]


def candidate_packs(
    packs_dir: Path | None, prior: tuple[float, float] | None = None, *, margin_m: float = 500.0
) -> list[InstalledPack]:
    """Packs to localize against, in the order to try them.

    With a rough ``prior`` (lat, lon): the packs covering it (within ``margin_m``), nearest first; if none
    covers it, every pack by distance. Without a prior (kidnapped): every installed pack, largest first
    (most likely to hold the drone). Raises :class:`PackNotFoundError` when the directory holds none."""
    packs = installed_packs(packs_dir)
    d = Path(packs_dir) if packs_dir is not None else default_packs_dir()
    if not packs:
        raise PackNotFoundError(
            f"{d}: no map packs installed", hint="install one with `foundloc pack install ARCHIVE --dir DIR`"
        )
    if prior is None:
        return sorted(packs, key=lambda p: (-p.area_km2, p.name))
    lat, lon = prior
    covering = packs_covering(d, lat, lon, margin_m)
    if covering:
        return covering
    return sorted(packs, key=lambda p: (p.distance_m(lon, lat), p.name))


def packs_to_try(
    pack: Path | None, packs_dir: Path | None, prior: tuple[float, float] | None = None
) -> list[Path]:
    """Resolve one pack, or a directory of packs, into the pack paths to localize against, in order."""
    if pack is not None and packs_dir is not None:
        raise ConfigError("pack/packs", "give either one pack or a directory of packs, not both")
    if pack is not None:
        return [Path(pack)]
    if packs_dir is not None:
        return [p.path for p in candidate_packs(packs_dir, prior)]
    raise ConfigError("pack", "no map pack given", hint="give a pack, or a directory of installed packs")


def find_installed(packs_dir: Path | None, key: str) -> InstalledPack:
    """The installed pack whose id starts with ``key`` (at least 4 characters) or whose name is ``key``."""
    packs = installed_packs(packs_dir)
    by_name = [p for p in packs if p.name == key or p.path.name == key]
    by_id = [p for p in packs if len(key) >= 4 and p.pack_id.startswith(key.lower())]
    found = by_name or by_id
    d = Path(packs_dir) if packs_dir is not None else default_packs_dir()
    if not found:
        raise PackNotFoundError(f"{d}: no installed pack with id or name {key!r}", hint="see `foundloc pack list`")
    if len(found) > 1:
        raise PackError(
            f"{key!r} matches several packs ({', '.join(p.short_id for p in found)})", hint="give more of the id"
        )
    return found[0]


@dataclass(frozen=True)
class InstallResult:
    pack: InstalledPack
    replaced: str | None  # id of the pack of the same name that was replaced
    already: bool  # the same pack was already installed: nothing changed


def install(
    source: Path,
    packs_dir: Path | None = None,
    *,
    log: Callable[[str], None] | None = None,
) -> InstallResult:
    """Install an archive or pack folder into ``packs_dir`` (see the module docstring)."""
    say = log or (lambda _m: None)
    d = Path(packs_dir) if packs_dir is not None else default_packs_dir()
    src = Path(source)
    if not src.exists():
        raise PackNotFoundError(f"{src}: no such archive or pack folder")
    try:
        d.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise PackError(f"{d}: cannot create the packs directory ({exc.strerror})", hint="give another --dir") from None
    tmp = arc.new_temp_dir(d, src.name.split(".")[0] or "pack")
    try:
        staged = _stage(src, d, tmp, say)
        pack = validate_pack(staged)  # every logical hash, schema, table vs arrays
        pack.close()
        name = staged.name
        target = d / name
        if target.exists():
            try:
                old = describe_installed(target)
            except (PackError, KeyError, TypeError, ValueError):
                old = None
            if old is not None and old.pack_id == pack.pack_id:
                say(f"{target}: this pack ({pack.short_id}) is already installed")
                return InstallResult(old, None, True)
        arc.fsync_tree(staged)
        replaced = None
        if target.exists():
            trash = d / f".trash-{name}-{uuid.uuid4().hex[:8]}"
            try:
                replaced = describe_installed(target).pack_id
            except (PackError, KeyError, TypeError, ValueError):
                replaced = "unreadable"
            os.rename(target, trash)
            os.rename(staged, target)
            shutil.rmtree(trash, ignore_errors=True)
        else:
            os.rename(staged, target)
        info = describe_installed(target)
        say(
            f"installed {info.name} ({info.short_id}, {info.n_tiles} tiles, {info.size_bytes / 1e6:.1f} MB) in {d}"
            + (f", replacing {replaced[:12]}" if replaced else "")
        )
        return InstallResult(info, replaced, False)
    except OSError as exc:
        raise PackError(
            f"{d}: install failed while writing ({exc.strerror or exc})",
            hint="free space or check the disk; installed packs were not changed",
        ) from None
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


def _stage(src: Path, packs_dir: Path, tmp: Path, say: Callable[[str], None]) -> Path:
    """Put a verified copy of ``src`` under ``tmp``; returns the staged ``NAME.fpack`` folder."""
    if src.is_dir():
        if not fmt.is_pack_dir(src):
            raise PackNotFoundError(f"{src}: not a map pack folder or archive")
        arc.check_space(packs_dir, _dir_size(src), f"{src.name}")
        validate_pack(src)
        out = tmp / src.name
        shutil.copytree(src, out)
        return out

    def on_header(h: arc.ArchiveHeader) -> None:
        say(f"{src}: pack {h.pack_name} id {h.pack_id[:12]}, {h.total_bytes / 1e6:.1f} MB")
        arc.check_space(packs_dir, h.total_bytes, h.pack_name)

    _, out = arc.extract_verified(src, tmp, expect_sha256=arc.read_sidecar_sha256(src), on_header=on_header)
    return out


def remove(packs_dir: Path | None, key: str) -> InstalledPack:
    """Remove the installed pack ``key`` (id prefix or name); the folder is renamed away before deletion."""
    p = find_installed(packs_dir, key)
    trash = p.path.parent / f".trash-{p.path.name}-{uuid.uuid4().hex[:8]}"
    os.rename(p.path, trash)
    shutil.rmtree(trash, ignore_errors=True)
    return p
