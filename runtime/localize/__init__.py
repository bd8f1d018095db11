"""Localization back-end: false-positive filtering, map alignment, EKF fusion and the staged pipeline.

Pure math (``filtering``, ``alignment``, ``ekf``, ``fusion``) has no I/O. ``pipeline.run`` opens a run and
hands the source's samples to ``loop.FrameLoop`` (one method per event: sensor sample, camera frame, finished
VPR queries, camera gap); ``odometry`` adapts the VIO, ``query`` is the keyframe query (VPR + sub-tile
registration) the ``worker`` thread runs, ``recorders`` write what a run records besides the trajectory,
``conf`` is the run configuration, ``pack_choice`` chooses among installed packs. Method after FoundLoc
(He et al. 2023, arXiv:2310.16299).
"""
