"""Draw docs/pipeline.png: the data path from orthophoto GeoTIFFs to a map pack to the drone's trajectory.

    python docs/pipeline.py            # writes docs/pipeline.png beside this script
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402 - after the backend choice
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch  # noqa: E402

GROUND = "#dce9f5"
ONBOARD = "#e3f1df"
DATA = "#fff2cc"
OUT = "#f8dfe0"


def box(ax, x, y, w, h, title, lines, color):  # type: ignore[no-untyped-def]
    ax.add_patch(FancyBboxPatch((x, y), w, h, boxstyle="round,pad=0.02,rounding_size=0.08",
                                fc=color, ec="#444444", lw=1.0))
    ax.text(x + w / 2, y + h - 0.17, title, ha="center", va="top", fontsize=10.5, weight="bold")
    ax.text(x + w / 2, y + h - 0.5, "\n".join(lines), ha="center", va="top", fontsize=8.2, linespacing=1.35)
    return (x, y, w, h)


def arrow(ax, a, b, label=None, side="right", rad=0.0):  # type: ignore[no-untyped-def]
    ax.add_patch(FancyArrowPatch(a, b, arrowstyle="-|>", mutation_scale=13, lw=1.3, color="#333333",
                                 connectionstyle=f"arc3,rad={rad}"))
    if label:
        mx, my = (a[0] + b[0]) / 2, (a[1] + b[1]) / 2
        ax.text(mx + (0.08 if side == "right" else -0.08), my + 0.06, label, fontsize=7.8, style="italic",
                ha="left" if side == "right" else "right", va="bottom", color="#333333")


def main() -> None:
    fig, ax = plt.subplots(figsize=(13.5, 7.6))
    ax.set_xlim(0, 13.5)
    ax.set_ylim(0, 7.6)
    ax.axis("off")

    # lanes
    ax.add_patch(FancyBboxPatch((0.1, 4.15), 13.3, 3.3, boxstyle="round,pad=0.0,rounding_size=0.1",
                                fc="#f4f8fc", ec="#9bb7d4", lw=1.0))
    ax.text(0.25, 7.3, "ground station: mapbuild (rasterio, Dask)", fontsize=11, weight="bold", color="#2f5f8f",
            va="top")
    ax.add_patch(FancyBboxPatch((0.1, 0.1), 13.3, 3.45, boxstyle="round,pad=0.0,rounding_size=0.1",
                                fc="#f6fbf4", ec="#a6c99b", lw=1.0))
    ax.text(0.25, 3.45, "onboard: foundloc (no rasterio, no Dask)", fontsize=11, weight="bold", color="#3f7a32",
            va="top")

    w, gap, x0 = 1.9, 0.27, 0.4
    col = [x0 + i * (w + gap) for i in range(6)]
    g1 = box(ax, col[0], 4.55, w, 2.05, "orthophotos", ["GeoTIFF, any CRS", "RGB/RGBA, 8/16 bit",
                                                        "several: mosaicked", "", "or mapbuild synth-map"], DATA)
    g2 = box(ax, col[1], 4.55, w, 2.05, "tile", ["north-up tiles in a", "metric CRS: 60 m", "square, every 40 m",
                                                 "windowed reads,", "valid fraction per tile"], GROUND)
    g3 = box(ax, col[2], 4.55, w, 2.05, "vocab + describe", ["dense features: DINO", "ViT facet or RootSIFT",
                                                             "k-means vocabulary", "VLAD per tile (+PCA)",
                                                             "faiss index"], GROUND)
    g4 = box(ax, col[3], 4.55, w, 2.05, "map pack", ["NAME.fpack/", "manifest.json (schema)", "tiles.duckdb",
                                                     "arrays.zarr, blobs/", "hashed, versioned"], DATA)
    g5 = box(ax, col[4], 4.55, w, 2.05, "export", ["tar.zst archive", "--onboard: slim", "",
                                                   "foundloc pack install", "(verified)"], GROUND)
    g6 = box(ax, col[5], 4.55, w, 2.05, "checks", ["mapbuild validate", "mapbuild inspect", "mapbuild eval-vpr",
                                                   "(recall on photos", "with known positions)"], GROUND)
    for a, b in ((g1, g2), (g2, g3), (g3, g4), (g4, g5)):
        arrow(ax, (a[0] + a[2], a[1] + a[3] / 2), (b[0], b[1] + b[3] / 2))
    arrow(ax, (g4[0] + g4[2] / 2 + 0.3, g4[1] + g4[3]), (g6[0] + g6[2] / 2, g6[1] + g6[3]), rad=-0.25)

    y, h = 1.1, 2.0
    s1 = box(ax, col[0], y, w, h, "sensors", ["nadir camera, IMU", "range / baro / compass", "(optional)", "",
                                               "flight folder, ROS bag", "or live MAVLink"], DATA)
    s2 = box(ax, col[1], y, w, h, "VIO", ["KLT tracks, ground", "homography RANSAC", "GTSAM fixed-lag",
                                           "smoother", "keyframe: 20 m or 4 s"], ONBOARD)
    s3 = box(ax, col[2], y, w, h, "keyframe query", ["orthorectified", "north-up at the", "pack's resolution",
                                                      "VLAD -> top-k tiles", "(own thread)"], ONBOARD)
    s4 = box(ax, col[3], y, w, h, "filter + register", ["DBSCAN over the", "top-k: false", "positives out",
                                                         "sub-tile registration", "-> metre-level fix"], ONBOARD)
    s5 = box(ax, col[4], y, w, h, "align + fuse", ["gravity-constrained", "yaw + translation", "(RANSAC, IRLS)",
                                                    "2-D EKF and", "status machine"], ONBOARD)
    s6 = box(ax, col[5], y, w, h, "outputs", ["trajectory.csv/.tum", "run.json", "", "MAVLink GPS_INPUT or",
                                               "VISION_POSITION_EST."], OUT)
    for a, b in ((s1, s2), (s2, s3), (s3, s4), (s4, s5), (s5, s6)):
        arrow(ax, (a[0] + a[2], a[1] + a[3] / 2), (b[0], b[1] + b[3] / 2))
    # the VIO's odometry also goes straight to the alignment, under the row
    arrow(ax, (s2[0] + s2[2] / 2, s2[1]), (s5[0] + s5[2] / 2, s5[1]), rad=0.15)
    ax.text((s2[0] + s5[0] + w) / 2, 0.24, "odometry (poses, covariance)", fontsize=8.2, style="italic",
            ha="center", color="#333333")
    # the pack feeds the onboard query (descriptors, index) and the registration (tile images)
    arrow(ax, (g4[0] + 0.3, g4[1]), (s3[0] + s3[2] - 0.3, s3[1] + s3[3]))
    arrow(ax, (g4[0] + g4[2] / 2 + 0.2, g4[1]), (s4[0] + s4[2] / 2 + 0.2, s4[1] + s4[3]))
    ax.text(g4[0] + g4[2] / 2 + 0.3, 4.1, "pack on the drone:", fontsize=8.2, style="italic", ha="left", va="center")
    ax.text(g4[0] + g4[2] / 2 + 0.3, 3.87, "descriptors, index, tiles", fontsize=8.2, style="italic", ha="left",
            va="center")
    fig.tight_layout()
    out = Path(__file__).with_name("pipeline.png")
    fig.savefig(out, dpi=110)
    print(out)


if __name__ == "__main__":
    main()
