"""Content hashes of pack parts. Hashes cover *decoded* content (array values, table rows), so they do not
change with compression settings or library versions, and any flipped stored byte still changes them
(a corrupt chunk either fails to decode or decodes to different values)."""

from __future__ import annotations

import hashlib
import json
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any, Protocol

import numpy as np

_BLOCK_BYTES = 16 * 1024 * 1024  # bounded memory while hashing large arrays


class ArrayLikeChunked(Protocol):
    shape: tuple[int, ...]
    dtype: Any

    def __getitem__(self, key: Any) -> Any: ...


def sha256_file(path: Path, *, block: int = 1 << 20) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(block):
            h.update(chunk)
    return h.hexdigest()


def sha256_bytes(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def canonical_json(obj: Any) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False).encode()


def json_hash(obj: Any) -> str:
    return hashlib.sha256(canonical_json(obj)).hexdigest()


def array_hash(arr: ArrayLikeChunked | np.ndarray) -> str:
    """sha256 of dtype, shape and C-order little-endian values; reads ``arr`` in blocks along axis 0."""
    return array_hashes(arr, blocks=False)[0]


def array_hashes(arr: ArrayLikeChunked | np.ndarray, *, blocks: bool = True) -> tuple[str, int, list[str]]:
    """:func:`array_hash`, the rows per block it reads (:func:`block_rows`) and, with ``blocks``, each
    block's :func:`block_hash`: one pass over the values."""
    dtype, shape = _canonical(arr)
    h = hashlib.sha256(f"{dtype.str}|{shape}".encode())
    if not shape:
        h.update(np.asarray(arr[()], dtype=dtype).tobytes())
        return h.hexdigest(), 0, []
    step = block_rows(arr)
    out = []
    for start in range(0, shape[0], step):
        data = np.ascontiguousarray(np.asarray(arr[start : start + step]), dtype=dtype).tobytes()
        h.update(data)
        if blocks:
            out.append(_block_digest(dtype, shape, start, data))
    return h.hexdigest(), step, out


def block_rows(arr: ArrayLikeChunked | np.ndarray) -> int:
    """Rows per block: about 16 MB, a whole number of chunks along axis 0."""
    dtype, shape = _canonical(arr)
    row_bytes = max(1, int(np.prod(shape[1:], dtype=np.int64)) * dtype.itemsize)
    chunks = getattr(arr, "chunks", None)
    step = max(1, _BLOCK_BYTES // row_bytes)
    if chunks:
        step = max(int(chunks[0]), (step // int(chunks[0])) * int(chunks[0]))
    return step


def block_hash(arr: ArrayLikeChunked | np.ndarray, start: int, step: int) -> str:
    """sha256 of rows ``start .. start + step`` of ``arr`` with its dtype, shape and the block's start: what a
    reader checks before it uses part of a large array (a block moved elsewhere in the array does not pass)."""
    dtype, shape = _canonical(arr)
    data = np.ascontiguousarray(np.asarray(arr[start : start + step]), dtype=dtype).tobytes()
    return _block_digest(dtype, shape, start, data)


def _block_digest(dtype: np.dtype[Any], shape: tuple[int, ...], start: int, data: bytes) -> str:
    return hashlib.sha256(f"{dtype.str}|{shape}|{start}|".encode() + data).hexdigest()


def _canonical(arr: ArrayLikeChunked | np.ndarray) -> tuple[np.dtype[Any], tuple[int, ...]]:
    dt = np.dtype(arr.dtype)
    return (dt.newbyteorder("<") if dt.byteorder == ">" else dt), tuple(int(s) for s in arr.shape)


def columns_hash(columns: Mapping[str, np.ndarray], order: Iterable[str]) -> str:
    """sha256 of named table columns (already sorted by id). Strings are hashed as NUL-joined UTF-8."""
    h = hashlib.sha256()
    for name in order:
        col = np.asarray(columns[name])
        h.update(name.encode() + b"\x00")
        if col.dtype.kind in "OUS":
            h.update(b"\x00".join(str(v).encode() for v in col.tolist()))
        else:
            h.update(np.ascontiguousarray(col, dtype=col.dtype.newbyteorder("<")).tobytes())
    return h.hexdigest()


def pack_id(manifest: Mapping[str, Any]) -> str:
    """Content id of a pack: a hash of everything that defines its content (not creation time or tool)."""
    content = {
        "schema_version": manifest.get("schema_version"),
        "sources": [s.get("sha256") for s in manifest.get("sources", [])],
        "crs": (manifest.get("crs") or {}).get("wkt"),
        "grid": manifest.get("grid"),
        "stages": {k: v.get("config") for k, v in (manifest.get("stages") or {}).items()},
        "arrays": {k: v.get("sha256") for k, v in (manifest.get("arrays") or {}).items()},
        "blobs": {k: v.get("sha256") for k, v in (manifest.get("blobs") or {}).items()},
        "tables": {k: v.get("sha256") for k, v in (manifest.get("tables") or {}).items()},
    }
    return json_hash(content)
