"""Write docs/configuration.md from the configuration dataclasses themselves: every field with its type, its
default and the comment beside it in the source, and every preset's overrides.

    python docs/gen_configuration.py          # rewrites docs/configuration.md beside this script

A configuration that moved (its module is not importable any more) is listed under "not found" instead of
failing, so the reference is regenerated, not hand-edited.
"""

from __future__ import annotations

import ast
import dataclasses
import enum
import importlib
import inspect
import json
import sys
import textwrap
import typing
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

# (section title, where to find it (module candidates), class name, presets attribute or None, how it is used)
SECTIONS: list[tuple[str, tuple[str, ...], str, str | None, str]] = [
    ("Localization pipeline (`foundloc run`)", ("runtime.localize.conf", "runtime.localize.pipeline", "runtime.config"),
     "PipelineConf", None,
     "The frame loop: keyframes, VPR query, filtering, registration, alignment and fusion. Written whole into "
     "`run.json`."),
    ("Sub-tile registration", ("runtime.localize.registration",), "RegistrationConf", None,
     "Registration of the orthorectified keyframe against the retrieved tiles."),
    ("Visual-inertial odometry (`--vio-preset`)", ("runtime.vio.conf",), "VioConf", "PRESETS",
     "Frontend, IMU model, GTSAM backend and initialisation. A preset is merged over these defaults, the "
     "flight's own IMU calibration over the preset (`runtime.vio.pipeline.conf_for_flight`)."),
    ("Visual place recognition (`mapbuild build --preset`)", ("runtime.vpr.conf",), "VprConf", "PRESETS",
     "Extractor, vocabulary, VLAD, PCA and index of a map pack. Recorded in the pack's `describe` stage; the "
     "runtime reads it from there."),
    ("Spatial verification (`run.json` `vpr.verify`, `foundloc run --conf`)", ("runtime.vpr.verify",), "VerifyConf",
     None, "The coarse screen and the verification that re-rank the VLAD shortlist when the heading is known."),
    ("Tiling (`mapbuild tile`, `--tile-preset`)", ("mapbuild.tiling",), "TileConf", "PRESETS",
     "The grid of tiles cut from the orthophotos."),
    ("Flight simulator (`mapbuild simulate`)", ("mapbuild.simulate.config",), "SimConf", None,
     "Route, dynamics, camera, sensors and appearance of a simulated flight (`flight.yaml` holds the resolved "
     "one)."),
    ("Generated maps (`mapbuild synth-map`)", ("mapbuild.synthmap",), "SynthMapConf", None,
     "A generated orthophoto."),
]


def _comments(cls: type) -> dict[str, str]:
    """Field name -> the comment on its line (or the comment lines right above it) in the class source."""
    try:
        src = textwrap.dedent(inspect.getsource(cls))
    except (OSError, TypeError):
        return {}
    lines = src.splitlines()
    out: dict[str, str] = {}
    for node in ast.parse(src).body[0].body:  # type: ignore[attr-defined]
        if not isinstance(node, ast.AnnAssign) or not isinstance(node.target, ast.Name):
            continue
        text = []
        for ln in range(node.lineno - 1, node.end_lineno or node.lineno):
            if "#" in lines[ln]:
                text.append(lines[ln].split("#", 1)[1].strip())
        if not text:  # a comment block right above the field
            k = node.lineno - 2
            while k >= 0 and lines[k].strip().startswith("#"):
                text.insert(0, lines[k].strip()[1:].strip())
                k -= 1
        out[node.target.id] = " ".join(t for t in text if not t.startswith("noqa") and not t.startswith("type:"))
    return out


def _type_name(tp: Any) -> str:
    if isinstance(tp, type):
        if issubclass(tp, enum.Enum):
            return " \\| ".join(f"`{m.value}`" for m in tp)
        return tp.__name__
    s = str(tp).replace("typing.", "")
    for mod in ("runtime.", "mapbuild."):
        while mod in s:
            i = s.index(mod)
            j = i
            while j < len(s) and (s[j].isalnum() or s[j] in "._"):
                j += 1
            s = s[:i] + s[i:j].rsplit(".", 1)[-1] + s[j:]
    return s.replace("NoneType", "None")


def _default(f: dataclasses.Field[Any]) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return dataclasses.MISSING


def _value(v: Any) -> str:
    if v is dataclasses.MISSING:
        return "(required)"
    if isinstance(v, enum.Enum):
        return f"`{v.value}`"
    if isinstance(v, Path):
        return f"`{v}`"
    if isinstance(v, float) and v != v:
        return "nan"
    text = json.dumps(v, default=str) if isinstance(v, (list, tuple, dict, str, bool)) or v is None else repr(v)
    return f"`{text}`" if len(text) <= 60 else f"`{text[:57]}...`"


def _rows(cls: type, prefix: str = "") -> list[str]:
    hints = typing.get_type_hints(cls)
    notes = _comments(cls)
    rows = []
    for f in dataclasses.fields(cls):
        tp = hints.get(f.name, f.type)
        default = _default(f)
        if dataclasses.is_dataclass(tp) and isinstance(tp, type):
            rows.extend(_rows(tp, f"{prefix}{f.name}."))
            continue
        note = notes.get(f.name, "").replace("|", "\\|")
        tname = _type_name(tp)
        tname = tname if "`" in tname else tname.replace("|", "\\|")  # enum values are escaped already
        rows.append(f"| `{prefix}{f.name}` | {tname} | {_value(default)} | {note} |")
    return rows


def _docline(cls: type) -> str:
    doc = inspect.getdoc(cls) or ""
    if doc.startswith(cls.__name__ + "("):  # the dataclass's generated signature, not a docstring
        return ""
    return " ".join(doc.split("\n\n")[0].split())


def _find(modules: tuple[str, ...], name: str) -> tuple[Any, Any] | None:
    for m in modules:
        try:
            mod = importlib.import_module(m)
        except ImportError:
            continue
        if hasattr(mod, name):
            return mod, getattr(mod, name)
    return None


def render() -> str:
    out = [
        "# Configuration reference",
        "",
        "Generated from the configuration dataclasses by `python docs/gen_configuration.py`: do not edit by hand.",
        "Every configuration is a frozen dataclass; a preset is a partial mapping merged over the defaults, and",
        "the resolved configuration goes whole into what it produced (`run.json`, the pack's manifest,",
        "`flight.yaml`). Nested fields are written with dots (`backend.lag_s`); a JSON or YAML file of the same",
        "nesting overrides any subset.",
        "",
    ]
    missing = []
    for title, modules, name, presets_attr, usage in SECTIONS:
        found = _find(modules, name)
        if found is None:
            missing.append(f"`{name}` (looked in {', '.join(modules)})")
            continue
        mod, cls = found
        out += [f"## {title}", "", f"`{mod.__name__}.{name}`. {usage}", ""]
        line = _docline(cls)
        if line:
            out += [line, ""]
        out += ["| field | type | default | meaning |", "|---|---|---|---|", *_rows(cls), ""]
        presets = getattr(mod, presets_attr, None) if presets_attr else None
        if presets:
            from runtime.config import to_dict

            out += ["Presets (overrides of the defaults above):", "", "| preset | overrides |", "|---|---|"]
            for pname, over in presets.items():
                text = json.dumps(to_dict(over), sort_keys=True) if over else "(the defaults)"
                out.append(f"| `{pname}` | `{text}` |")
            out.append("")
    if missing:
        out += ["## Not found", "", *[f"- {m}" for m in missing], ""]
    return "\n".join(out)


def main() -> None:
    path = Path(__file__).with_name("configuration.md")
    path.write_text(render())
    print(path)


if __name__ == "__main__":
    main()
