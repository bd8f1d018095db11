"""The VIO+IP baseline survives a VIO reset: it re-anchors on the true pose when the restarted VIO tracks again, as
the paper's baseline would, instead of dead-reckoning on from a pose it never sees the truth of again.

The odometry is the flight's truth, recorded (``RecordedOdometry``), with a reset injected as the estimator makes one
(runtime.vio.pipeline): a RESET frame at the last pose, 1.5 s of INITIALISING frames at the origin while the drone
flies on, then the new window continuing from the pose it held (continuous in the odometry frame, so it is off by the
distance flown meanwhile)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from reliability_helpers import WORLD_CACHE, build_world

from runtime.frames import quat_wxyz_to_R
from runtime.types import VioStatus

REINIT_S = 1.5


@pytest.fixture(scope="module")
def world(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    if "w" not in WORLD_CACHE:
        WORLD_CACHE["w"] = build_world(tmp_path_factory.mktemp("relworld"))
    return WORLD_CACHE["w"]


def _odometry_with_a_reset(fl: object, path: Path) -> tuple[np.ndarray, int, int]:
    gt = fl.groundtruth  # type: ignore[attr-defined]
    t = np.array([int(x) for x in fl.frame_t_ns])  # type: ignore[attr-defined]
    k = np.clip(np.searchsorted(gt.t_ns, t), 0, len(gt.t_ns) - 1)
    T = np.repeat(np.eye(4)[None], len(t), axis=0)
    for i, j in enumerate(k):
        T[i, :3, :3] = quat_wxyz_to_R(gt.q_wxyz[j])
        T[i, :3, 3] = gt.p_enu[j] - gt.p_enu[k[0]]
    status = np.array([VioStatus.TRACKING.value] * len(t), dtype=object)
    i_reset = len(t) // 3
    i_back = i_reset + int(round(REINIT_S * fl.camera.rate_hz))  # type: ignore[attr-defined]
    status[i_reset] = VioStatus.RESET.value
    status[i_reset + 1:i_back] = VioStatus.INITIALISING.value
    T[i_back:, :3, 3] -= T[i_back, :3, 3] - T[i_reset, :3, 3]  # resumes where it held, the flown part lost
    T[i_reset + 1:i_back] = np.eye(4)
    np.savez(path, t_ns=t, T_odom_body=T, status=status.astype(str))
    return t, i_reset, i_back


def test_vio_ip_reanchors_on_the_truth_after_a_vio_reset(world: dict[str, Path], tmp_path: Path) -> None:
    from runtime.commands.eval import truth_in_pack
    from runtime.eval.metrics import interpolate_truth
    from runtime.flight import Flight
    from runtime.localize.conf import pipeline_conf
    from runtime.localize.fusion import Baseline
    from runtime.localize.loop import FrameLoop, MapGeometry
    from runtime.localize.odometry import RecordedOdometry
    from runtime.localize.recorders import OdometryLog, RetrievalLog
    from runtime.output import TrajectoryWriter, read_trajectory
    from runtime.pack import MapPack
    from runtime.sources import CameraFrame, SourceSpec

    fl = Flight.open(world["flight"])
    t, i_reset, i_back = _odometry_with_a_reset(fl, tmp_path / "odometry.npz")
    pack = MapPack.open(world["pack"], verify=False)
    e0, n0, e1, n1 = pack.bounds
    out = tmp_path / "out"
    out.mkdir()
    writer = TrajectoryWriter(out)
    loop = FrameLoop(pipeline_conf(Baseline.VIO_IP), geometry=MapGeometry(40.0, np.array([(e0 + e1) / 2,
                                                                                          (n0 + n1) / 2]), 300.0),
                     odometry=RecordedOdometry(tmp_path / "odometry.npz"), worker=None, external=[], writer=writer,
                     sinks=[], odometry_log=OdometryLog(out), retrieval_log=RetrievalLog(out, True), truth=None,
                     truth_flight=fl, pack=pack, live=False, has_range=False, has_heading=False,
                     say=lambda s: None, n_known=None)
    source = SourceSpec(flight=world["flight"]).open(decode_images=False)
    with writer:
        for s in source:
            if isinstance(s, CameraFrame):
                loop.on_frame(s)
            else:
                loop.on_sample(s)
            loop.on_pending(s.t_ns)
        source.close()
        loop.retrieval_log.close()
    assert loop.state.n_resets == 1
    tr = read_trajectory(out / "trajectory.csv")
    tt, en_t, _ = truth_in_pack(world["flight"], pack)
    err = np.hypot(*(tr.en - interpolate_truth(tr.t_ns, tt, en_t)).T)
    before, after = err[:i_reset], err[i_back:]
    assert np.median(before) < 1.0, np.median(before)  # the truth as odometry: the baseline is exact
    # re-anchored when the VIO tracks again: the distance flown while it re-initialised is not in the error
    flown = float(np.linalg.norm(np.diff(en_t[(tt >= t[i_reset]) & (tt <= t[i_back])], axis=0), axis=1).sum())
    assert flown > 5.0
    assert np.max(after) < 1.0, (np.max(after), flown)
