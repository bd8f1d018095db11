"""The onboard extractor loop: same features through the buffered frame path (runtime.features.frame),
bf16 and int8 fidelity to fp32 and one model per process (runtime.features.fast), process settings applied
by tune_process and never by making an extractor (runtime.features.tuning)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
import torch

from runtime.errors import ConfigError
from runtime.features import Backend, ExtractorConf, Facet, Precision, random_vit_extractor, tuning
from runtime.features.fast import cosine_fidelity, int8_extractor, shared_extractor
from runtime.features.frame import FrameExtractor

CONF = ExtractorConf(backend=Backend.DINO_V1, layer=3, facet=Facet.KEY, input_hw=(64, 80))


def _image(seed: int = 0, hw: tuple[int, int] = (90, 120)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = rng.random((*hw, 3)) * 255
    img[: hw[0] // 2] *= 0.5  # some structure: a darker half
    return img.astype(np.uint8)


def test_frame_path_matches_the_extractor() -> None:
    ex = random_vit_extractor(CONF, "dino_vits16")
    fe = FrameExtractor(ex)
    for seed, hw in ((0, (90, 120)), (1, (40, 50)), (2, (64, 80))):  # shrink, enlarge, same size
        img = _image(seed, hw)
        ref = ex.extract_batch([img, img])[0]  # a batch takes the allocating path
        np.testing.assert_allclose(fe(img), ref, atol=1e-5)
        # the extractor's own one-image call (the runtime's keyframe query) is the buffered frame path
        np.testing.assert_allclose(ex(img), ref, atol=1e-5)
    buf = ex._frame._u8
    ex(_image(4))
    assert ex._frame._u8 is buf  # the same input buffer, frame after frame
    rgba = np.dstack([_image(3), np.full((90, 120), 255, np.uint8)])
    np.testing.assert_allclose(fe(rgba), ex.extract_batch([rgba[..., :3], rgba[..., :3]])[0], atol=1e-5)


def test_bf16_and_int8_fidelity_to_fp32() -> None:
    ex = random_vit_extractor(CONF, "dino_vits16", seed=5)
    exb = random_vit_extractor(dataclasses.replace(CONF, precision=Precision.BF16), "dino_vits16", seed=5)
    img = _image(4)
    ref = ex(img)
    mean_b, min_b = cosine_fidelity(ref, FrameExtractor(exb)(img))
    assert mean_b >= 0.99 and min_b > 0.9
    q = int8_extractor(ex)
    fc1 = dict(q.model.named_modules())["blocks.0.mlp.fc1"]
    assert type(fc1).__module__.startswith("torch.ao.nn.quantized")
    mean_q, _ = cosine_fidelity(ref, q(img))
    assert mean_q >= 0.99
    assert cosine_fidelity(ref, -ref)[0] < -0.99  # the measure can fail


def test_one_model_per_process_and_threads() -> None:
    conf = ExtractorConf(input_hw=(64, 64))  # RootSIFT: no weights needed
    a, b = shared_extractor(conf), shared_extractor(dataclasses.replace(conf))
    assert a is b and shared_extractor(ExtractorConf(input_hw=(96, 96))) is not a
    before = torch.get_num_threads()
    try:
        assert tuning.tune_process(1, retain_memory=False).threads == 1 and torch.get_num_threads() == 1
    finally:
        torch.set_num_threads(before)
    with pytest.raises(ConfigError, match="threads"):
        tuning.tune_process(0)


def test_making_an_extractor_leaves_the_process_alone() -> None:
    """Threads and the allocator are the entry point's (tune_process), not a side effect of an extractor."""
    before = torch.get_num_threads()
    other = 1 if before != 1 else 2
    retained = tuning._retained
    ex = random_vit_extractor(dataclasses.replace(CONF, threads=other), "dino_vits16")
    ex(_image())
    assert torch.get_num_threads() == before
    assert tuning._retained is retained


_ALLOCATOR = """
import ctypes, ctypes.util, json, sys
import numpy as np
from runtime.features import Backend, ExtractorConf, Facet, random_vit_extractor
from runtime.features.tuning import tune_process

tuned = tune_process().retained_memory  # what the entry points call before any frame
conf = ExtractorConf(backend=Backend.DINO_V1, layer=3, facet=Facet.KEY, input_hw=(64, 80))
ex = random_vit_extractor(conf, "dino_vits16")
ex(np.zeros((64, 80, 3), np.uint8))
libc = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6")


class MallInfo2(ctypes.Structure):
    _fields_ = [(n, ctypes.c_size_t) for n in
                ("arena", "ordblks", "smblks", "hblks", "hblkhd", "usmblks", "fsmblks", "uordblks", "fordblks",
                 "keepcost")]


libc.mallinfo2.restype = MallInfo2
libc.malloc.restype, libc.malloc.argtypes = ctypes.c_void_p, [ctypes.c_size_t]
libc.free.argtypes = [ctypes.c_void_p]


def block(nbytes):  # (bytes newly mapped for the block, heap bytes given back to the kernel on free)
    m0 = libc.mallinfo2()
    ptr = libc.malloc(nbytes)
    ctypes.memset(ptr, 1, nbytes)
    m1 = libc.mallinfo2()
    libc.free(ptr)
    m2 = libc.mallinfo2()
    return m1.hblkhd - m0.hblkhd, m1.arena - m2.arena


print(json.dumps({"retained": tuned, "activation": block(16 << 20), "huge": block(96 << 20)}))
"""


def test_tuned_process_keeps_freed_activation_memory_mapped() -> None:
    """The paper's ViT-S/8 frame frees and reallocates activations of several MB every op. Without
    ``retain_freed_memory`` glibc maps such blocks fresh from the kernel (zero-filled pages, a fault each) and
    returns them on free; with it (``tune_process``, which the entry points call) blocks up to 32 MB come from
    the heap and the heap is not trimmed, so the next frame reuses the same pages. Asserted on the allocator's own
    accounting (mallinfo2), not on page-fault counts, which depend on the kernel and glibc build."""
    import json
    import platform
    import subprocess
    import sys
    from pathlib import Path

    if platform.libc_ver()[0] != "glibc":
        from runtime.features.tuning import retain_freed_memory

        assert retain_freed_memory() is False  # the allocator is left alone where it is not glibc
        return
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", _ALLOCATOR], cwd=root, capture_output=True, text=True,
                         check=True, timeout=300)
    got = json.loads(out.stdout.split("\n")[-2])
    assert got["retained"] is True
    mapped, trimmed = got["activation"]
    assert mapped == 0 and trimmed == 0, got  # a 16 MB activation: from the heap, and kept there when freed
    mapped, _ = got["huge"]
    assert mapped >= 96 << 20, got  # the measure can fail: a block over the 32 MB limit is still mapped apart
