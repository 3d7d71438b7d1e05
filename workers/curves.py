"""Learning-curve plots (PNG) from training metrics."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def moving_average(x: Sequence[float] | np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over up to ``window`` values (shorter at the start)."""
    a = np.asarray(x, dtype=np.float64)
    if a.size == 0:
        return a
    c = np.cumsum(np.insert(a, 0, 0.0))
    idx = np.arange(1, a.size + 1)
    lo = np.maximum(idx - window, 0)
    return (c[idx] - c[lo]) / (idx - lo)


def _save_success_axes(fig: plt.Figure, ax: plt.Axes, path: Path, title: str, ylabel: str) -> None:
    """Label a success-rate plot against episodes (0.9 target line), save it and close it."""
    ax.axhline(0.9, color="grey", lw=0.8, ls="--")
    ax.set_xlabel("episode")
    ax.set_ylabel(ylabel)
    ax.set_ylim(-0.02, 1.02)
    ax.set_title(title)
    ax.legend(loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_training_curve(
    path: Path,
    title: str,
    episodes: Sequence[int],
    success: Sequence[float],
    eval_episodes: Sequence[int],
    eval_success: Sequence[float],
    window: int = 100,
    switches: Sequence[int] = (),
) -> None:
    """Training success (moving average) and greedy evaluation success vs episode.

    ``switches`` marks the episodes where a curriculum moved to its next stage.
    """
    fig, ax = plt.subplots(figsize=(6, 4))
    for i, e in enumerate(switches):
        ax.axvline(e, color="tab:red", lw=0.8, ls=":", label="stage switch" if i == 0 else None)
    ax.plot(
        episodes, moving_average(success, window), label=f"training (ε-greedy, {window}-ep mean)"
    )
    if eval_episodes:
        ax.plot(eval_episodes, eval_success, marker="o", ms=3, label="greedy evaluation")
    _save_success_axes(fig, ax, path, title, "success rate")


def plot_mean_std(
    path: Path,
    title: str,
    curves: dict[str, tuple[np.ndarray, np.ndarray]],
    ylabel: str = "greedy success rate",
) -> None:
    """Mean ± std bands: ``curves[label] = (x (T,), y (seeds, T))``."""
    fig, ax = plt.subplots(figsize=(6, 4))
    for label, (x, y) in curves.items():
        m, s = y.mean(axis=0), y.std(axis=0)
        (line,) = ax.plot(x, m, label=f"{label} (n={y.shape[0]})")
        ax.fill_between(x, m - s, m + s, color=line.get_color(), alpha=0.2)
    _save_success_axes(fig, ax, path, title, ylabel)
