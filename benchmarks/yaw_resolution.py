"""How well a heightmap pins peg-in-hole's peg yaw: an ideal observer (issue 31.4).

A policy can square a held peg with its hole only as well as the heightmap tells
the peg's yaw. This script asks what the best possible observer could read. It
knows the peg's size and the fast path's rendering rule: a pixel reads the peg's
height when any of its k x k supersamples falls inside the square. It then
searches yaws (1 degree apart, modulo the square's 90 degrees) and sub-pixel
positions (``--position-steps`` per axis over one pixel) for the footprints
closest to the one rendered. Every yaw whose footprint is as close as the best
one is consistent with what the policy sees, and the episode's ambiguity is the
largest of their errors from the true yaw.

The tolerance is geometric. A square of side s, turned by a in a square hole of
side s + c and perfectly centred, fits while s (cos a + sin a) <= s + c: 10.1
degrees at peg-in-hole's 25 mm and 4 mm. Any position error shrinks it.

The baseline, measured in the same run, is the task's own pixel size (5 mm);
``--pixel-sizes`` adds finer ones (the workspace keeps its 0.5 m, so the
heightmap grows). Scenes are off the lattice, from the train split's episodes
at ``--seed`` onwards (scratch seeds, no test or final episode). Writes
``yaw_resolution.csv`` (one row per scene and pixel size) and
``yaw_resolution.png`` (the ambiguity's distribution per pixel size) under
``--out``; the last line is one JSON object.

    python benchmarks/yaw_resolution.py                       # about a minute
    python benchmarks/yaw_resolution.py --scenes 100 --pixel-sizes 0.005 0.0025
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray
from run_dirs import saved_figure

from shared.sim.scene import WorkspaceConfig
from shared.tables import write_csv
from shared.tasks import make_task
from shared.tasks.peg_in_hole import PegInHole, PegInHoleConfig

SIDE = PegInHoleConfig().peg_side
"""The nominal peg's side."""
CLEARANCE = PegInHoleConfig().clearance
"""Its hole's clearance, both sides together."""


def tolerance_deg(side: float = SIDE, clearance: float = CLEARANCE) -> float:
    """Largest turn (degrees) at which a centred square peg still fits its square hole."""
    lo, hi = 0.0, math.pi / 4
    for _ in range(60):
        mid = (lo + hi) / 2
        if side * (math.cos(mid) + math.sin(mid)) <= side + clearance:
            lo = mid
        else:
            hi = mid
    return math.degrees(lo)


def footprint(
    shape: tuple[int, int],
    corner: tuple[int, int],
    pixel: float,
    origin: tuple[float, float],
    pose: tuple[float, float, float],
    k: int,
) -> NDArray[np.bool_]:
    """Pixels of a window (``shape`` from pixel ``corner``) that a square at ``pose``
    covers by the fast path's rule: any of a pixel's k x k supersamples inside it."""
    rows, cols = np.mgrid[corner[0] : corner[0] + shape[0], corner[1] : corner[1] + shape[1]]
    x, y, yaw = pose
    c, s = math.cos(yaw), math.sin(yaw)
    lit = np.zeros(shape, bool)
    offsets = ((np.arange(k) + 0.5) / k - 0.5) * pixel
    for dx in offsets:
        for dy in offsets:
            wx = origin[0] + cols * pixel + dx - x
            wy = origin[1] - rows * pixel - dy - y
            u, v = c * wx + s * wy, -s * wx + c * wy
            lit |= (np.abs(u) <= SIDE / 2) & (np.abs(v) <= SIDE / 2)
    return lit


def ambiguity(
    seen: NDArray[np.bool_],
    corner: tuple[int, int],
    pixel: float,
    origin: tuple[float, float],
    truth: tuple[float, float, float],
    k: int,
    steps: int,
) -> tuple[float, int, int]:
    """(largest error in degrees of the yaws consistent with ``seen``, how many there
    are, the best footprint's mismatched pixels)."""
    x, y, yaw = truth
    shifts = np.linspace(-pixel / 2, pixel / 2, steps)
    fits = []
    for deg in np.arange(0.0, 90.0, 1.0):
        a = math.radians(deg)
        best = min(
            int(np.sum(footprint(seen.shape, corner, pixel, origin, (x + u, y + v, a), k) != seen))
            for u in shifts
            for v in shifts
        )
        fits.append((best, deg))
    least = min(b for b, _ in fits)
    true = math.degrees(yaw) % 90.0
    errors = [min(abs(d - true), 90.0 - abs(d - true)) for b, d in fits if b == least]
    return max(errors), len(errors), least


def scene_rows(pixel: float, scenes: int, seed: int, steps: int) -> list[dict[str, Any]]:
    """One row per scene at ``pixel`` metres per pixel."""
    ws = WorkspaceConfig(pixel_size=pixel)
    task = make_task("peg-in-hole", off_lattice=True, split="train", workspace=ws)
    assert isinstance(task, PegInHole)
    rows = []
    try:
        for i in range(scenes):
            obs = task.reset(seed=seed + i)
            (x, y, _), yaw = task.scene.pose(task.objects[0])
            hm = obs.heightmap
            mask = hm.data > 0.05  # the peg's top (60 mm) above the fixture's (40 mm)
            r, c = np.nonzero(mask)
            r0, c0 = max(r.min() - 2, 0), max(c.min() - 2, 0)
            window = mask[r0 : r.max() + 3, c0 : c.max() + 3]
            worst, n, miss = ambiguity(
                window, (r0, c0), hm.pixel_size, hm.origin, (x, y, yaw), ws.supersample, steps
            )
            rows.append(
                {
                    "pixel_mm": round(pixel * 1000, 3),
                    "seed": seed + i,
                    "true_yaw_deg": round(math.degrees(yaw) % 90.0, 2),
                    "consistent_yaws": n,
                    "ambiguity_deg": round(worst, 2),
                    "best_mismatch_px": miss,
                }
            )
    finally:
        task.close()
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenes", type=int, default=40)
    ap.add_argument("--seed", type=int, default=900_000, help="first scratch train-split seed")
    ap.add_argument("--pixel-sizes", type=float, nargs="+", default=[0.005, 0.0025])
    ap.add_argument("--position-steps", type=int, default=11, help="sub-pixel shifts per axis")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/out/yaw_resolution"))
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    limit = tolerance_deg()
    rows: list[dict[str, Any]] = []
    summary: dict[str, dict[str, float]] = {}
    for pixel in a.pixel_sizes:
        mine = scene_rows(pixel, a.scenes, a.seed, a.position_steps)
        rows += mine
        amb = np.array([r["ambiguity_deg"] for r in mine])
        summary[f"{pixel * 1000:g} mm"] = {
            "median_ambiguity_deg": round(float(np.median(amb)), 2),
            "p90_ambiguity_deg": round(float(np.percentile(amb, 90)), 2),
            "share_beyond_tolerance": round(float(np.mean(amb > limit)), 3),
            "share_beyond_half_tolerance": round(float(np.mean(amb > limit / 2)), 3),
        }
    write_csv(a.out / "yaw_resolution.csv", rows)
    with saved_figure(
        a.out / "yaw_resolution.png", "yaw ambiguity an ideal observer has (degrees)", "scenes"
    ) as ax:
        for pixel in a.pixel_sizes:
            vals = [r["ambiguity_deg"] for r in rows if r["pixel_mm"] == round(pixel * 1000, 3)]
            ax.hist(vals, bins=np.arange(0, 21, 1), alpha=0.5, label=f"{pixel * 1000:g} mm pixels")
        ax.axvline(limit, color="k", linestyle="--", label=f"fit tolerance {limit:.1f} deg")
    base = summary[f"{a.pixel_sizes[0] * 1000:g} mm"]["median_ambiguity_deg"]
    print(
        json.dumps(
            {
                "scenes": a.scenes,
                "tolerance_deg": round(limit, 2),
                "by_pixel": summary,
                "median_vs_baseline": {
                    k: round(v["median_ambiguity_deg"] / base, 2) if base else None
                    for k, v in summary.items()
                },
            }
        )
    )


if __name__ == "__main__":
    main()
