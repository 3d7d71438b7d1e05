"""Pictures a person reads: a heightmap upscaled, with the chosen pose drawn on it.

One step's picture is the heightmap the step acted on, upscaled ``SCALE`` times
(nearest), in viridis from 0 to ``vmax`` metres with a height scale beside it;
the chosen pose as a marker at its (x, y) with a line along the jaw axis theta
(the jaws close along theta), a disc for a pick and a square for a place; the
other ranked answers as faint small marks of the same colours (no jaw line:
dozens of them would hide the heightmap); and a caption
under it (step, action, Q, reward, executed or no-op). The robot client
(``robot_client.run``) and ``deictic render`` (``workers.render``) both draw
with it. Positions go through :func:`shared.heightmap.world_to_pixel`, the one
definition of the heightmap frame. Torch-free, like the rest of ``shared``
outside ``shared.learning``.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import NamedTuple

import numpy as np
from matplotlib import colormaps
from PIL import Image, ImageDraw, ImageFont

from shared.heightmap import Heightmap, world_to_pixel

SCALE = 4
"""Picture pixels per heightmap pixel (a 100 x 100 heightmap becomes 400 x 400)."""
PICK = (255, 40, 40)
"""Colour of pick marks (red: not in viridis)."""
PLACE = (255, 255, 255)
"""Colour of place marks (white: not in viridis)."""
OUTLINE = (0, 0, 0)
JAW_HALF_M = 0.0425
"""Half the drawn jaw line in metres: the Robotiq 2F-85 opens 85 mm."""
MARK_R = 6
"""Radius in picture pixels of the chosen pose's marker."""
ALT_R = 3
"""Radius in picture pixels of an alternative's mark."""
ALT_ALPHA = 110
"""Opacity (of 255) of the alternatives' marks: faint, the chosen pose stands out."""
BAR_W = 64
"""Width of the height scale to the right of the heightmap."""
CAPTION_H = 36
"""Height of the caption band under the heightmap (two lines)."""
FONT_SIZE = 13


class Mark(NamedTuple):
    """A pose to draw: the effector (``pick`` or ``place``) at workspace (x, y), jaw axis theta."""

    effector: str
    x: float
    y: float
    theta: float


def colour(effector: str) -> tuple[int, int, int]:
    """The marker colour of ``effector``."""
    return PICK if effector == "pick" else PLACE


def picture_xy(hm: Heightmap, x: float, y: float, scale: int = SCALE) -> tuple[float, float]:
    """Picture (column, row) coordinates of the workspace point (x, y) on ``hm``'s picture.

    ``world_to_pixel`` gives fractional (row, col) with integers at pixel centres; pixel
    (r, c) covers picture pixels [c*scale, (c+1)*scale) x [r*scale, (r+1)*scale).
    """
    row, col = world_to_pixel(np.array([x, y]), hm.origin, hm.pixel_size)
    return float((col + 0.5) * scale), float((row + 0.5) * scale)


def step_caption(
    label: str, effector: str, q: float | None, reward: float, executed: bool | None
) -> str:
    """``label: pick Q=0.93 reward=0 executed`` (Q and executed/no-op where known)."""
    parts = [f"{label}: {effector}"]
    if q is not None:
        parts.append(f"Q={q:.3f}")
    parts.append(f"reward={reward:g}")
    if executed is not None:
        parts.append("executed" if executed else "no-op")
    return " ".join(parts)


def _font() -> ImageFont.FreeTypeFont | ImageFont.ImageFont:
    return ImageFont.load_default(size=FONT_SIZE)


def _heightmap_rgb(hm: Heightmap, vmax: float, scale: int) -> Image.Image:
    rgb = colormaps["viridis"](np.clip(hm.data / max(vmax, 1e-6), 0.0, 1.0))[..., :3]
    img = Image.fromarray((rgb * 255).astype(np.uint8))
    h, w = hm.shape
    return img.resize((w * scale, h * scale), Image.Resampling.NEAREST)


def _height_scale(draw: ImageDraw.ImageDraw, left: int, height: int, vmax: float) -> None:
    """A vertical viridis bar, 0 at the bottom and ``vmax`` at the top, labelled in cm."""
    top, bottom, width = 8, height - 8, 12
    cmap = colormaps["viridis"]
    for v in range(top, bottom + 1):
        frac = (bottom - v) / max(bottom - top, 1)
        r, g, b, _ = cmap(frac)
        draw.line([(left, v), (left + width, v)], fill=(int(r * 255), int(g * 255), int(b * 255)))
    font = _font()
    for frac in (0.0, 0.5, 1.0):
        tick = bottom - frac * (bottom - top)
        draw.line([(left + width, tick), (left + width + 3, tick)], fill=(255, 255, 255))
        label = f"{frac * vmax * 100:.1f} cm"
        draw.text((left + width + 5, tick), label, fill=(255, 255, 255), font=font, anchor="lm")


def _jaw_ends(hm: Heightmap, m: Mark, scale: int) -> list[tuple[float, float]]:
    dx, dy = JAW_HALF_M * math.cos(m.theta), JAW_HALF_M * math.sin(m.theta)
    return [picture_xy(hm, m.x + s * dx, m.y + s * dy, scale) for s in (-1.0, 1.0)]


def _marker(
    draw: ImageDraw.ImageDraw,
    u: float,
    v: float,
    effector: str,
    r: float,
    fill: tuple[int, ...],
    outline: tuple[int, ...] = OUTLINE,
) -> None:
    box = [(u - r, v - r), (u + r, v + r)]
    if effector == "pick":
        draw.ellipse(box, fill=fill, outline=outline)
    else:
        draw.rectangle(box, fill=fill, outline=outline)


def draw_step(
    hm: Heightmap,
    caption: str,
    chosen: Mark | None = None,
    alternatives: Sequence[Mark] = (),
    vmax: float = 0.1,
    scale: int = SCALE,
) -> Image.Image:
    """The picture of one step: ``hm`` with ``chosen`` and the faint ``alternatives``.

    ``chosen`` None draws the heightmap alone (an episode's start). The image is
    ``(W * scale + BAR_W, H * scale + CAPTION_H)``; the heightmap sits at its top left,
    so :func:`picture_xy` gives a pose's pixel in the returned image.
    """
    h, w = hm.shape
    side_w, side_h = w * scale, h * scale
    img = Image.new("RGB", (side_w + BAR_W, side_h + CAPTION_H), (0, 0, 0))
    img.paste(_heightmap_rgb(hm, vmax, scale), (0, 0))
    if alternatives:
        overlay = Image.new("RGBA", img.size, (0, 0, 0, 0))
        faint = ImageDraw.Draw(overlay)
        for m in alternatives:
            u, v = picture_xy(hm, m.x, m.y, scale)
            tint = (*colour(m.effector), ALT_ALPHA)
            _marker(faint, u, v, m.effector, ALT_R, tint, (*OUTLINE, ALT_ALPHA))
        img = Image.alpha_composite(img.convert("RGBA"), overlay).convert("RGB")
    draw = ImageDraw.Draw(img)
    if chosen is not None:
        # Drawn last and opaque, so the chosen pose's own pixel has its colour.
        ends = _jaw_ends(hm, chosen, scale)
        draw.line(ends, fill=OUTLINE, width=5)
        draw.line(ends, fill=colour(chosen.effector), width=3)
        u, v = picture_xy(hm, chosen.x, chosen.y, scale)
        _marker(draw, u, v, chosen.effector, MARK_R, colour(chosen.effector))
    _height_scale(draw, side_w + 6, side_h, vmax)
    font = _font()
    draw.text((6, side_h + 3), caption, fill=(255, 255, 255), font=font)
    legend = "red disc: pick   white square: place   line: jaw axis"
    if alternatives:
        legend += "   faint: other top-k"
    draw.text((6, side_h + 19), legend, fill=(170, 170, 170), font=font)
    return img


def write_gif(frames: Sequence[Image.Image], path: Path, ms_per_frame: int = 700) -> Path:
    """Write ``frames`` as a looping GIF at ``path``, one GIF frame per picture."""
    path.parent.mkdir(parents=True, exist_ok=True)
    first, *rest = frames
    first.save(path, save_all=True, append_images=rest, duration=ms_per_frame, loop=0)
    return path
