"""Draw docs/figures/workspace_frame.png: the heightmap grid in the workspace frame.

python docs/figures/workspace_frame.py
"""

from __future__ import annotations

import math
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from server.openapi import example_heightmap  # noqa: E402
from shared.heightmap import centred_origin, pixel_to_world  # noqa: E402


def main() -> None:
    shape, ps = (100, 100), 0.005
    origin = centred_origin(shape, ps)
    hm = example_heightmap(shape, ps, origin)
    hm[15:25, 65:75] = 0.02  # a second, lower block, far right
    fig, ax = plt.subplots(figsize=(6.4, 6.0))
    # Pixel (r, c) is drawn at its workspace (x, y): extent spans pixel edges.
    x0, y0 = pixel_to_world(np.array([-0.5, -0.5]), origin, ps)
    x1, y1 = pixel_to_world(np.array([shape[0] - 0.5, shape[1] - 0.5]), origin, ps)
    im = ax.imshow(hm * 100, cmap="viridis", extent=(x0, x1, y1, y0), origin="upper")
    fig.colorbar(im, ax=ax, label="height above table (cm)", shrink=0.8)
    ax.annotate("", xy=(0.1, 0), xytext=(0, 0), arrowprops={"arrowstyle": "->", "color": "w"})
    ax.annotate("", xy=(0, 0.1), xytext=(0, 0), arrowprops={"arrowstyle": "->", "color": "w"})
    ax.text(0.105, -0.012, "+x", color="w")
    ax.text(0.006, 0.103, "+y", color="w")
    ax.text(0.004, -0.018, "(0, 0)", color="w", fontsize=8)
    th = math.pi / 4
    ax.plot([0, 0.06 * math.cos(th)], [0, 0.06 * math.sin(th)], color="orange", lw=2)
    ax.text(0.045, 0.02, "θ (CCW from +x):\njaw closing axis", color="orange", fontsize=8)
    ox, oy = origin
    ax.plot([ox], [oy], "rs", ms=5)
    ax.text(
        ox + 0.01, oy - 0.02, "pixel (0, 0) = origin\nrow 0: far edge (+y)", color="r", fontsize=8
    )
    ax.text(0, y1 + 0.008, "robot side (near edge, last row)", ha="center", color="w", fontsize=8)
    ax.set_xlabel("x (m), columns →")
    ax.set_ylabel("y (m), rows run along −y")
    ax.set_title("Workspace frame of /v1/act (z up, out of the page)")
    fig.tight_layout()
    out = Path(__file__).with_name("workspace_frame.png")
    fig.savefig(out, dpi=110)
    print(out)


if __name__ == "__main__":
    main()
