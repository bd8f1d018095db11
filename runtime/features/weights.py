"""A local directory of model checkpoints, each recorded with its sha256 (nothing is ever downloaded).

Layout: ``$FOUNDLOC_WEIGHTS`` (default ``~/.cache/foundloc/weights``) holds the checkpoint files and
``registry.json`` mapping a name to ``{file, sha256, bytes, arch, source}``. The sha256 is the checkpoint's
identity in a map pack's manifest, so a pack built with one checkpoint refuses queries from another.

Registered files are always in the official hub layout (what :func:`runtime.features.vit.load_vit` reads);
``source`` records what the user gave when it was converted from another layout (``mapbuild weights add``
converts Hugging Face and ONNX checkpoints, :mod:`mapbuild.weights_convert`): that file's name, sha256,
format and the sha256 of the converted tensors.
"""

from __future__ import annotations

import hashlib
import json
import os
import shutil
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

from runtime.errors import WeightsError


def weights_dir() -> Path:
    return Path(os.environ.get("FOUNDLOC_WEIGHTS", Path.home() / ".cache" / "foundloc" / "weights"))


def sha256_file(path: Path, chunk: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with path.open("rb") as f:
        while b := f.read(chunk):
            h.update(b)
    return h.hexdigest()


@dataclass(frozen=True)
class WeightsEntry:
    name: str
    path: Path
    sha256: str
    bytes: int
    arch: str | None
    source: Mapping[str, object] = field(default_factory=dict)  # provenance of a converted checkpoint


def _registry_path(root: Path) -> Path:
    return root / "registry.json"


def _read_registry(root: Path) -> dict[str, dict[str, object]]:
    p = _registry_path(root)
    if not p.exists():
        return {}
    try:
        data = json.loads(p.read_text())
    except json.JSONDecodeError as exc:
        raise WeightsError(f"{p}: registry is not valid JSON ({exc})", hint="fix or delete it and re-add") from None
    return dict(data)


def list_weights(root: Path | None = None) -> list[WeightsEntry]:
    root = root or weights_dir()
    out = []
    for name, e in sorted(_read_registry(root).items()):
        out.append(
            WeightsEntry(
                name,
                root / str(e["file"]),
                str(e["sha256"]),
                int(e["bytes"]),  # type: ignore[call-overload]
                None if e.get("arch") is None else str(e.get("arch")),
                dict(e.get("source") or {}),  # type: ignore[call-overload]
            )
        )
    return out


def add_weights(
    name: str,
    src: Path,
    *,
    root: Path | None = None,
    link: bool = False,
    arch: str | None = None,
    overwrite: bool = False,
    source: Mapping[str, object] | None = None,
    move: bool = False,
) -> WeightsEntry:
    """Check that ``src`` loads strictly as a DINO ViT, copy (or link, or ``move``) it in and record its sha256.

    ``source`` is stored beside it (the provenance of a converted checkpoint); ``move`` renames ``src``
    (a converted file written next to the registry) instead of copying it.
    """
    from runtime.features.vit import load_vit

    root = root or weights_dir()
    if not name or not name.replace("-", "").replace("_", "").replace(".", "").isalnum():
        raise WeightsError(f"weights name {name!r} must be letters, digits, '-', '_' or '.'")
    src = Path(src)
    reg = _read_registry(root)
    if name in reg and not overwrite:
        raise WeightsError(f"weights {name!r} are already registered", hint="pass --overwrite to replace them")
    load_vit(src, arch=arch)  # refuses anything that is not a strictly matching, pickle-free checkpoint
    root.mkdir(parents=True, exist_ok=True)
    dst = root / f"{name}{src.suffix}"
    if link:
        if dst.exists() or dst.is_symlink():
            dst.unlink()
        dst.symlink_to(src.resolve())
    elif move:
        src.replace(dst)
    elif src.resolve() != dst.resolve():
        tmp = dst.with_suffix(dst.suffix + ".part")
        shutil.copyfile(src, tmp)
        tmp.replace(dst)
    old = reg.get(name)
    if old is not None and old.get("file") != dst.name and (root / str(old["file"])).is_file():
        (root / str(old["file"])).unlink()  # replaced by a file of another type
    sha = sha256_file(dst)
    prov = dict(source or {})
    reg[name] = {"file": dst.name, "sha256": sha, "bytes": dst.stat().st_size, "arch": arch, "source": prov}
    tmp_reg = _registry_path(root).with_suffix(".json.part")
    tmp_reg.write_text(json.dumps(reg, indent=2, sort_keys=True))
    tmp_reg.replace(_registry_path(root))
    return WeightsEntry(name, dst, sha, dst.stat().st_size, arch, prov)


def resolve_weights(name_or_path: str, *, root: Path | None = None) -> tuple[Path, str]:
    """(checkpoint path, sha256) of a registered name or of an existing file path."""
    root = root or weights_dir()
    reg = _read_registry(root)
    if name_or_path in reg:
        e = reg[name_or_path]
        path = root / str(e["file"])
        if not path.exists():
            raise WeightsError(
                f"weights {name_or_path!r}: file {path} is gone", hint="re-add it with `mapbuild weights add`"
            )
        if path.stat().st_size != int(e["bytes"]):  # type: ignore[call-overload]
            raise WeightsError(
                f"weights {name_or_path!r}: {path} changed size since it was registered",
                hint="re-add it with `mapbuild weights add --overwrite`",
            )
        return path, str(e["sha256"])
    path = Path(name_or_path).expanduser()
    if path.is_file():
        return path, sha256_file(path)
    known = ", ".join(sorted(reg)) or "none"
    raise WeightsError(
        f"weights {name_or_path!r} are neither registered in {root} nor a file",
        hint=f"registered: {known}; add with `mapbuild weights add NAME PATH`",
    )
