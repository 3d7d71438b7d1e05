"""The release: every simulated task trained and measured on one code hash, the sealed final split.

One command makes every figure of a release, in parts if need be:

1. **Train** 3 seeds per task from the task's shipped recipe, ``deictic train --task
   T --seed S --threads 1 --out OUT/runs/T/seedS --resume --no-progress``. A run is
   reused only when its ``settings.json`` records this tree's code hash
   (``shared.code_hash``); an interrupted one resumes.
2. **Evaluate** each seed's validation-chosen ``best.safetensors`` through the
   product: ``deictic serve --checkpoint best.safetensors`` and ``deictic robot
   --backend sim`` (UR5 twin, stitched wrist views) on the sealed ``final`` split,
   objects at continuous poses (``--off-lattice``, the release figure) and on
   lattice poses (``--no-off-lattice``, for comparison), ``--episodes`` (>= 200)
   per seed and condition, the twin at the checkpoint's pixel size
   (:func:`twin_calibration`). Episode i of seed S resets with FINAL_SEED + S *
   SEED_STRIDE + i, in the final seed stream. This script alone unseals the split:
   it hands ``deictic robot`` the release key, the code hash, in
   ``DEICTIC_RELEASE_KEY`` (docs/evaluation.md); every other command refuses it.
3. **Record** ``OUT/manifest.json``: commit, code hash, machine, every command,
   each checkpoint's SHA-256, each result's files and wall time, and the parts the
   release ran in. A result is reused only when its code hash and checkpoint hash
   are the manifest's; an OUT begun on other code is refused (exit 2), so the
   figures of one manifest all come from one code hash.
4. **Report** from the manifest alone: ``results.csv``, ``results.md`` and
   ``release.png`` (shared.stats: Wilson per seed, the two-level bootstrap over
   seeds and episodes, the worst seed; stack-rect's three measures). The last
   stdout line is one JSON object of headline figures.

    python benchmarks/release.py                       # the release: 7 tasks x 3 seeds
    python benchmarks/release.py --tasks stack-3 --seeds 0 1 2 --episodes 200
    python benchmarks/release.py --smoke --out /tmp/release-smoke   # minutes, tiny budget

``--kept`` prints, one per line, the files of the release folder to commit between
parts (a release outlives a session, and the session's disk): the manifest and
report, every run's summaries, ``train.log`` and chosen checkpoint (``best.safetensors``;
the last one, ``checkpoint.safetensors``, and the servers' logs are left), each
result's CSVs, and the resume state (``state.safetensors``, ``state_replay.npz``) of the
trainings still unfinished, never a finished run's replay or a per-step picture. The
folder stays in ``tests/test_repository.py``'s ``UNFINISHED_RUNS`` until the release
ends; docs/evaluation.md gives the lines that commit a part.

``--ship`` writes each task's chosen seed (best on validation) to
``shared/shipped_policies`` with a card that names the release figure, and
publishes the manifest and the report to ``docs/results/release/`` (the
manifest the cards name; ``tests/test_shipped_policies.py`` checks them).
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import run_dirs
from run_dirs import deictic_cmd

from shared.atomic import atomic_write
from shared.code_hash import RELEASE_KEY_ENV, ROOT, code_hash
from shared.net import free_port, wait_ready
from shared.seeding import SPAN, STREAMS
from shared.stats import SeedEpisodes, over_seeds, stack_rect_measures
from shared.tables import read_csv, write_csv
from workers.run_state import REPLAY_FILE, STATE_FILE

FINAL_SEED = STREAMS.index("final") * SPAN
"""The final seed stream's first reset seed."""
SEED_STRIDE = 1_000_000
"""Reset seeds per training seed: episode i of seed S resets with
FINAL_SEED + S * SEED_STRIDE + i."""
MIN_EPISODES = 200
"""Episodes per seed and condition below which a run is a smoke run, not a release."""
CONDITIONS: dict[str, tuple[str, ...]] = {
    "off_lattice": ("--off-lattice",),
    "on_lattice": ("--no-off-lattice",),
}
"""The release figure (objects at continuous poses), then the lattice for comparison:
each condition's ``deictic robot`` flags (benchmarks/robustness.py adds its axes)."""
PUBLISHED = Path("docs/results/release")
"""Where ``--ship`` publishes the manifest and report, relative to the repository root."""
PROTOCOL = (
    "benchmarks/release.py: deictic serve (refine {refine}) + deictic robot --backend sim (UR5 "
    "twin, stitched wrist views), split final, final seed stream, {condition}, {episodes} "
    "episodes per seed"
)
SIM_CALIBRATION = ROOT / "robot_client" / "calibration.sim.toml"
"""The twin's calibration; its workspace's pixel size is 5 mm."""
RUN_CALIBRATION = "calibration.toml"
"""A run's twin calibration when its policy reads another pixel size (:func:`twin_calibration`)."""
SMOKE_TRAIN = ("--episodes", "4", "--eval-every", "2", "--eval-episodes", "2", "--last-stage", "1")
"""Train flags of ``--smoke``: a few episodes of the first stage, to exercise every part."""


class MixedCodeError(RuntimeError):
    """Something in the release folder was made by other code than this tree's."""


@dataclass(frozen=True)
class ReleaseTask:
    """A task's figures to reach (docs/evaluation.md, issue 31)."""

    figure: float
    """Every seed at or above this (the paper's, or ours where it has none)."""
    mean: float
    """The mean over seeds at or above this."""
    per_attempt: bool = False
    """stack-rect: scored per stacking attempt; its mean target is per pick attempt."""
    refine: str = "off"
    """``deictic serve --refine`` of the task's release (shared.learning.refine), chosen on
    validation scenes (benchmarks/refine.py, benchmarks/robust_recipes.py)."""


TASKS = {
    # Validation, 30 episodes off the lattice, the recipe's seed 0: 0.93 unrefined, 1.00 at
    # 3x5x5 (benchmarks/robust_recipes.py, docs/notebook/benchmarks.md).
    "cubes-in-row": ReleaseTask(0.94, 0.97, refine="3x5x5"),
    "stack-3": ReleaseTask(0.90, 0.97),
    "stack-4": ReleaseTask(0.84, 0.95),
    "stack-rect": ReleaseTask(0.80, 0.90, per_attempt=True),
    "cube-in-mug": ReleaseTask(0.94, 0.97),
    # Validation, 50 scratch episodes off the lattice, the cell-search recipe's seeds 0 and
    # 1: 0.92 and 0.96 at 3x9x5, 0.94 and 0.96 at 5x9x5 for twice the decision time
    # (docs/notebook/benchmarks.md, "the cell search").
    "peg-in-hole": ReleaseTask(0.90, 0.97, refine="3x9x5"),
    "block-align": ReleaseTask(0.95, 0.97),
}


def stack_rect_possible() -> int:
    """The most stacks a stack-rect episode can make: one per pick/place pair of its step
    limit, and one fewer than its blocks."""
    from shared.tasks.stack_rect import BLOCKS, StackRectConfig

    return min(len(BLOCKS) - 1, StackRectConfig().max_steps // 2)


def git_commit(root: Path = ROOT) -> str:
    """HEAD's hash, with ``-dirty`` when tracked files differ from it; ``unknown`` outside git."""
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=root,
            capture_output=True,
            text=True,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("-dirty" if dirty else "")


def machine() -> dict[str, object]:
    return {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpus": os.cpu_count(),
        "python": platform.python_version(),
    }


class Manifest:
    """``OUT/manifest.json``: what the release ran and measured, written after every part."""

    def __init__(self, path: Path, doc: dict[str, Any]) -> None:
        self.path = path
        self.doc = doc
        self._lock = threading.Lock()

    @classmethod
    def open(cls, out: Path, code: str, commit: str) -> Manifest:
        """The release in ``out``, or a new one; MixedCodeError when it was begun on other code."""
        path = out / "manifest.json"
        if path.is_file():
            doc = json.loads(path.read_text())
            if doc.get("code_hash") != code:
                raise MixedCodeError(
                    f"{out} holds a release of code {str(doc.get('code_hash'))[:12]}, this tree is "
                    f"{code[:12]}: refusing to mix code hashes (use a new --out)"
                )
        else:
            doc = {"code_hash": code, "commit": commit, "runs": {}, "results": {}, "parts": []}
        doc["parts"].append({"commit": commit, "machine": machine(), "started": time.time()})
        return cls(path, doc)

    @property
    def code(self) -> str:
        return str(self.doc["code_hash"])

    def check_tree(self) -> None:
        """MixedCodeError when the sources changed since the release began (a release runs
        on a tree nobody edits meanwhile)."""
        now = code_hash()
        if now != self.code:
            raise MixedCodeError(
                f"the sources changed during the release ({self.code[:12]} -> {now[:12]}): "
                "refusing to mix code hashes (restore them, or use a new --out)"
            )

    def update(self, section: str, key: str, entry: Mapping[str, Any]) -> None:
        with self._lock:
            self.doc[section][key] = dict(entry)
            self.save()

    def save(self) -> None:
        text = json.dumps(self.doc, indent=1, sort_keys=True) + "\n"
        atomic_write(self.path, lambda tmp: Path(tmp).write_text(text))

    def finish_part(self, wall_s: float) -> None:
        with self._lock:
            self.doc["parts"][-1]["wall_s"] = round(wall_s, 1)
            self.doc["wall_s"] = round(sum(p.get("wall_s", 0.0) for p in self.doc["parts"]), 1)
            self.save()


def recorded_code(settings: Path) -> str | None:
    """The code hash a run recorded in its ``settings.json``; None if it has none."""
    if not settings.is_file():
        return None
    return json.loads(settings.read_text()).get("code_hash")


def run_key(task: str, seed: int) -> str:
    return f"{task}/seed{seed}"


def train_command(task: str, seed: int, d: Path, smoke: bool) -> list[str]:
    cmd = [*deictic_cmd(), "train", "--task", task, "--seed", str(seed), "--threads", "1"]
    cmd += ["--out", str(d), "--resume", "--no-progress"]
    return cmd + list(SMOKE_TRAIN if smoke else ())


def train(task: str, seed: int, out: Path, manifest: Manifest, smoke: bool) -> dict[str, Any]:
    """Train (or resume, or reuse) one seed; its manifest entry. MixedCodeError when the run
    in its folder was made by other code."""
    manifest.check_tree()
    d = out / "runs" / task / f"seed{seed}"
    recorded = recorded_code(d / "settings.json")
    if d.exists() and any(d.iterdir()) and recorded != manifest.code:
        raise MixedCodeError(
            f"{d} was trained by code {str(recorded)[:12]}, this tree is {manifest.code[:12]}: "
            "refusing to reuse it (use a new --out)"
        )
    cmd = train_command(task, seed, d, smoke)
    t0 = time.perf_counter()
    summary = run_dirs.train(cmd, d)
    if recorded_code(d / "settings.json") != manifest.code:
        raise MixedCodeError(f"{d} records no code hash or another one")
    best = d / "best.safetensors"
    entry = {
        "task": task,
        "seed": seed,
        "dir": str(d),
        "train_command": " ".join(cmd),
        "code_hash": manifest.code,
        "checkpoint": str(best),
        "checkpoint_sha256": run_dirs.sha256(best),
        "chosen_on": json.loads((d / "best.json").read_text()),
        "train_episodes": summary.get("episodes_done"),
        "env_steps": summary.get("env_steps"),
        "train_wall_s": summary.get("wall_s"),
        "part_wall_s": round(time.perf_counter() - t0, 1),
        "smoke": smoke,
    }
    manifest.update("runs", run_key(task, seed), entry)
    return entry


def twin_calibration(run: Mapping[str, Any]) -> Path:
    """The calibration ``deictic robot`` runs the twin with: the shipped sim calibration,
    or, when the checkpoint's heightmap has another pixel size (peg-in-hole's 2.5 mm),
    that file with its workspace's ``pixel_size`` set to the checkpoint's, written as
    ``RUN_CALIBRATION`` in the run's folder (the twin stitches the heightmap at the
    calibration's pixel size, and refuses one that is not its task's)."""
    import tomllib

    from robot_client.calibration import parse_calibration
    from shared.learning.checkpoint import read_checkpoint

    pixel = float(read_checkpoint(str(run["checkpoint"]))[1].spec.heightmap.pixel_size)
    text = SIM_CALIBRATION.read_text()
    if abs(tomllib.loads(text)["workspace"]["pixel_size"] - pixel) < 1e-12:
        return SIM_CALIBRATION
    head, sep, rest = text.partition("[workspace]")
    lines = rest.splitlines(keepends=True)
    at = next(i for i, line in enumerate(lines) if line.startswith("pixel_size"))
    lines[at] = f"pixel_size = {pixel!r}  # the checkpoint's (benchmarks/release.py)\n"
    path = Path(str(run["dir"])) / RUN_CALIBRATION
    made = head + sep + "".join(lines)
    if parse_calibration(tomllib.loads(made), str(path)).workspace.pixel_size != pixel:
        raise RuntimeError(f"{path}: the workspace's pixel size did not take")
    atomic_write(path, lambda tmp: Path(tmp).write_text(made))
    return path


def robot_commands(
    task: str,
    seed: int,
    run: Mapping[str, Any],
    flags: Sequence[str],
    episodes: int,
    port: int,
    out: Path,
) -> tuple[list[str], list[str]]:
    url = f"http://127.0.0.1:{port}"
    serve = [*deictic_cmd(), "serve", "--checkpoint", str(run["checkpoint"]), "--port", str(port)]
    serve += ["--threads", "1", "--refine", TASKS[task].refine]
    robot = [
        *deictic_cmd(), "robot", "--server", url, "--backend", "sim", "--task", task,
        "--split", "final", "--episodes", str(episodes),
        "--seed", str(FINAL_SEED + seed * SEED_STRIDE), *flags, "--out", str(out),
        "--calibration", str(twin_calibration(run)),
    ]  # fmt: skip
    return serve, robot


def evaluate(
    run: Mapping[str, Any],
    condition: str,
    episodes: int,
    manifest: Manifest,
    conditions: Mapping[str, Sequence[str]] = CONDITIONS,
) -> dict[str, Any]:
    """One seed's checkpoint through server and twin on the final split under
    ``conditions[condition]``'s flags; its manifest entry, reused while the code hash,
    the checkpoint and the episode count are the same."""
    task, seed = str(run["task"]), int(run["seed"])
    key = f"{run_key(task, seed)}/{condition}"
    kept = manifest.doc["results"].get(key)
    if kept is not None:
        if kept["code_hash"] != manifest.code:
            raise MixedCodeError(f"result {key} was measured on other code")
        if kept["checkpoint_sha256"] == run["checkpoint_sha256"] and kept["episodes"] == episodes:
            return dict(kept)
    manifest.check_tree()
    out = Path(str(run["dir"])) / f"final_{condition}"
    port = free_port()
    flags = conditions[condition]
    serve, robot = robot_commands(task, seed, run, flags, episodes, port, out)
    env = {**os.environ, RELEASE_KEY_ENV: manifest.code}
    t0 = time.perf_counter()
    with open(Path(str(run["dir"])) / f"serve_final_{condition}.log", "w") as log:
        server = subprocess.Popen(serve, stdout=log, stderr=subprocess.STDOUT)
        try:
            wait_ready(f"http://127.0.0.1:{port}", server, timeout=120)
            proc = subprocess.run(robot, capture_output=True, text=True, env=env, check=False)
        finally:
            server.terminate()
            server.wait(30)
    if proc.returncode != 0:
        raise RuntimeError(f"{' '.join(robot)} exited {proc.returncode}: {proc.stderr[-2000:]}")
    entry = {
        "task": task,
        "seed": seed,
        "condition": condition,
        "episodes": episodes,
        "code_hash": manifest.code,
        "checkpoint_sha256": run["checkpoint_sha256"],
        "serve_command": " ".join(serve),
        "robot_command": " ".join(robot),
        "robot_env": f"{RELEASE_KEY_ENV}=<code hash>",
        "episodes_csv": str(out / "episodes.csv"),
        "steps_csv": str(out / "steps.csv"),
        "flags": list(flags),
        "protocol": PROTOCOL.format(
            condition=condition.replace("_", " "), episodes=episodes, refine=TASKS[task].refine
        ),
        "wall_s": round(time.perf_counter() - t0, 1),
    }
    manifest.update("results", key, entry)
    return entry


# -- the report, from the manifest alone ---------------------------------------------


def seed_measures(task: str, result: Mapping[str, Any]) -> dict[str, SeedEpisodes]:
    """A result's measures as per-episode numerators/denominators: ``success`` (the
    episode's; stack-rect: stacks per stacking attempt), and stack-rect's ``per_pick``
    and ``every_stack``."""
    seed = int(result["seed"])
    eps = read_csv(Path(str(result["episodes_csv"])))
    if not TASKS[task].per_attempt:
        return {"success": SeedEpisodes.of(seed, [e["success"] == "True" for e in eps])}
    steps = read_csv(Path(str(result["steps_csv"])))
    m = stack_rect_measures(seed, [int(e["episode"]) for e in eps], steps, stack_rect_possible())
    return {"success": m.per_place, "per_pick": m.per_pick, "every_stack": m.every_stack}


def table(doc: Mapping[str, Any], draws: int = 10_000) -> list[dict[str, object]]:
    """One row per task, condition and measure: mean over seeds, its interval, the worst
    seed and each seed's figure with its Wilson interval."""
    results: Mapping[str, Mapping[str, Any]] = doc["results"]
    rows: list[dict[str, object]] = []
    for task in TASKS:
        for condition in CONDITIONS:
            mine = [r for r in results.values() if (r["task"], r["condition"]) == (task, condition)]
            if not mine:
                continue
            per_seed = [seed_measures(task, r) for r in sorted(mine, key=lambda r: r["seed"])]
            for measure in per_seed[0]:
                s = over_seeds([m[measure] for m in per_seed], draws)
                rows.append(
                    {
                        "task": task,
                        "condition": condition,
                        "measure": measure,
                        "mean": round(s.mean, 4),
                        "ci95_low": round(s.low, 4),
                        "ci95_high": round(s.high, 4),
                        "worst_seed": s.worst_seed,
                        "worst": round(s.worst, 4),
                        "worst_wilson_low": round(s.worst_low, 4),
                        "seeds": " ".join(
                            f"{k}:{v[0]:.3f}[{v[1]:.3f},{v[2]:.3f}]" for k, v in s.per_seed.items()
                        ),
                        "trials": s.trials,
                        "figure": TASKS[task].figure,
                        "mean_target": TASKS[task].mean,
                        "code_hash": doc["code_hash"],
                    }
                )
    by = {(r["task"], r["measure"], r["condition"]): r for r in rows}
    for r in rows:
        on = by.get((r["task"], r["measure"], "on_lattice"))
        r["on_lattice_mean"] = on["mean"] if on else ""
        r["off_minus_on"] = round(float(str(r["mean"])) - float(str(on["mean"])), 4) if on else ""
    return rows


def markdown(rows: Sequence[Mapping[str, object]], doc: Mapping[str, Any]) -> str:
    cols = ("task", "condition", "measure", "mean", "ci95", "worst", "seeds", "trials", "figure")
    lines = [
        f"# Release on code {str(doc['code_hash'])[:12]} (commit {doc['commit']})",
        "",
        "Made by benchmarks/release.py from manifest.json; split final, UR5 twin through "
        "deictic serve. ci95: two-level bootstrap over seeds and episodes, never narrower "
        "than the pooled Wilson interval; worst: the worst seed; seeds: seed:rate[Wilson 95%].",
        "",
    ]
    plain = ("task", "condition", "measure", "mean", "seeds", "trials", "figure")
    return "\n".join(lines + md_table(cols, rows, plain)) + "\n"


def md_table(
    cols: Sequence[str], rows: Sequence[Mapping[str, object]], plain: Sequence[str]
) -> list[str]:
    """A markdown table of ``rows``: the ``plain`` columns as they are, ``ci95`` as
    [low, high] and ``worst`` with its seed."""
    lines = ["| " + " | ".join(cols) + " |", "| " + " | ".join("---" for _ in cols) + " |"]
    for r in rows:
        cells = {
            **{k: str(r[k]) for k in plain},
            "ci95": f"[{r['ci95_low']}, {r['ci95_high']}]",
            "worst": f"{r['worst']} (seed {r['worst_seed']})",
        }
        lines.append("| " + " | ".join(cells[c] for c in cols) + " |")
    return lines


def plot(rows: Sequence[Mapping[str, object]], path: Path) -> None:
    """Each task's seeds (Wilson bars) and mean (bootstrap band), off and on the lattice."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    main = [r for r in rows if r["measure"] == "success"]
    tasks = list(dict.fromkeys(str(r["task"]) for r in main))
    fig, ax = plt.subplots(figsize=(max(4.0, 1.4 * len(tasks)), 3.5))
    for shift, (condition, colour) in zip(
        (-0.15, 0.15), (("off_lattice", "tab:blue"), ("on_lattice", "tab:grey")), strict=True
    ):
        for i, task in enumerate(tasks):
            for r in main:
                if (r["task"], r["condition"]) != (task, condition):
                    continue
                mean, low, high = (float(str(r[k])) for k in ("mean", "ci95_low", "ci95_high"))
                ax.errorbar(i + shift, mean, [[mean - low], [high - mean]], fmt="s", color=colour)
                for part in str(r["seeds"]).split():
                    rate = float(part.split(":")[1].split("[")[0])
                    ax.plot(i + shift + 0.06, rate, ".", color=colour, alpha=0.6)
            ax.plot([i - 0.3, i + 0.3], [TASKS[task].figure] * 2, "k--", lw=0.8)
    ax.set_xticks(range(len(tasks)), tasks, rotation=20)
    ax.set_ylabel("success (final split)")
    ax.set_ylim(0, 1.02)
    ax.set_title("release: off the lattice (blue), on it (grey); dashes: the figure to reach")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def report(out: Path, doc: Mapping[str, Any], draws: int) -> dict[str, object]:
    """Write the table and plot from the manifest; the headline figures."""
    rows = table(doc, draws)
    if rows:
        write_csv(out / "results.csv", rows)
        (out / "results.md").write_text(markdown(rows, doc))
        plot(rows, out / "release.png")
    headline: dict[str, object] = {
        "code_hash": doc["code_hash"],
        "commit": doc["commit"],
        "wall_s": doc.get("wall_s"),
    }
    for r in rows:
        headline[f"{r['task']}/{r['condition']}/{r['measure']}"] = {
            "mean": r["mean"],
            "ci95": [r["ci95_low"], r["ci95_high"]],
            "worst": r["worst"],
        }
    return headline


# -- between parts -------------------------------------------------------------------

KEPT_SUFFIXES = (".json", ".csv", ".md", ".png")
"""Summaries; of the checkpoints only the chosen one (``best.safetensors``), and of the
logs only the training's (``train.log``: its stage switches; a server's access log is
megabytes of request lines) are kept."""
KEPT_NAMES = ("best.safetensors", "train.log", RUN_CALIBRATION)


def kept_paths(out: Path) -> list[Path]:
    """The files of release folder ``out`` that a later part needs or the report reads
    (module docstring, ``--kept``), in sorted order."""
    kept = []
    for p in sorted(out.rglob("*")):
        if not p.is_file() or "heightmaps" in p.relative_to(out).parts or p.suffix == ".tmp":
            continue
        if p.name in (STATE_FILE, REPLAY_FILE):  # kept while the training is unfinished
            if not (p.parent / "train.json").exists():  # the training goes on
                kept.append(p)
        elif p.suffix in KEPT_SUFFIXES or p.name in KEPT_NAMES:
            kept.append(p)
    return kept


# -- shipping ------------------------------------------------------------------------


def ship(task: str, doc: Mapping[str, Any]) -> str:
    """Ship ``task``'s seed chosen on validation (furthest stage, then validation success,
    then the lower seed) with a card that names its release figure (docs/evaluation.md)."""
    from shared.learning.checkpoint import read_checkpoint, with_card
    from shared.shipped_policies import POLICY_DIR

    runs = [r for r in doc["runs"].values() if r["task"] == task]
    pick = max(
        runs,
        key=lambda r: (r["chosen_on"]["stage"], r["chosen_on"]["validation_success"], -r["seed"]),
    )
    key = run_key(task, pick["seed"])
    off, on = (doc["results"][f"{key}/{c}"] for c in CONDITIONS)
    figure = seed_measures(task, off)["success"]
    meta = read_checkpoint(pick["checkpoint"])[1]
    card = {
        "task": task,
        "stage": meta.task_options.get("stage"),
        "recipe": f"{task}.deictic",
        "seed": pick["seed"],
        "train_command": pick["train_command"],
        "code_version": meta.code_version,
        "code_hash": doc["code_hash"],
        "checkpoint_sha256": pick["checkpoint_sha256"],
        "serve_refine": TASKS[task].refine,
        "chosen_on": json.dumps(pick["chosen_on"]),
        "test_success": round(figure.rate, 4),
        "test_ci95": [round(v, 4) for v in figure.interval()],
        "test_episodes": off["episodes"],
        "test_condition": off["protocol"],
        "test_command": off["robot_command"],
        "release": {
            "manifest": str(PUBLISHED / "manifest.json"),
            "key": f"{key}/off_lattice",
            "code_hash": doc["code_hash"],
            "checkpoint_sha256": pick["checkpoint_sha256"],
            "protocol": off["protocol"],
            "success": round(figure.rate, 4),
            "ci95": [round(v, 4) for v in figure.interval()],
            "episodes": off["episodes"],
            "on_lattice_success": round(seed_measures(task, on)["success"].rate, 4),
        },
    }
    dst = POLICY_DIR / f"{task}.safetensors"
    with_card(pick["checkpoint"], dst, card)
    return str(dst)


@dataclass(frozen=True)
class Part:
    """What one part of a release (or of its robustness axes) runs, from the command line."""

    tasks: list[str]
    seeds: list[int]
    episodes: int
    out: Path
    smoke: bool


def add_part_args(ap: argparse.ArgumentParser, per: str, minimum: int) -> None:
    """The options every part takes: tasks, seeds, episodes ``per`` seed and condition
    (default ``minimum``), the release folder, the smoke budget, jobs and draws."""
    ap.add_argument(
        "--tasks", nargs="+", choices=list(TASKS), help="default: all (smoke: block-align)"
    )
    ap.add_argument("--seeds", nargs="+", type=int, help="default: 0 1 2 (smoke: 0)")
    ap.add_argument("--episodes", type=int, help=f"per seed and {per} (default {minimum})")
    ap.add_argument(
        "--out", type=Path, help="the release folder (default benchmarks/out/release[-smoke])"
    )
    ap.add_argument("--smoke", action="store_true", help="a tiny budget: every part, no figure")
    ap.add_argument("--jobs", type=int, default=1, help="runs at once (one core each)")
    ap.add_argument("--draws", type=int, default=10_000, help="bootstrap resamples")


def part_of(a: argparse.Namespace, minimum: int, name: str) -> Part | None:
    """The part ``a`` asks for, with its defaults; None (said on stderr) when its episodes
    are under ``minimum`` without ``--smoke``."""
    episodes = a.episodes or (2 if a.smoke else minimum)
    if episodes < minimum and not a.smoke:
        print(f"{name}: --episodes {episodes} < {minimum} needs --smoke", file=sys.stderr)
        return None
    return Part(
        tasks=a.tasks or (["block-align"] if a.smoke else list(TASKS)),
        seeds=a.seeds or ([0] if a.smoke else [0, 1, 2]),
        episodes=episodes,
        out=a.out or Path("benchmarks/out") / ("release-smoke" if a.smoke else "release"),
        smoke=a.smoke,
    )


def run_part(
    part: Part, jobs: int, one: Callable[[Manifest, Mapping[str, Any]], None], name: str
) -> Manifest | None:
    """Train (or reuse) every task and seed of ``part`` and run ``one(manifest, run)`` on
    each, ``jobs`` at once, into the release folder's manifest; None (said on stderr)
    when the folder holds other code's or another budget's release."""
    part.out.mkdir(parents=True, exist_ok=True)
    t0 = time.perf_counter()
    try:
        manifest = Manifest.open(part.out, code_hash(), git_commit())
        if manifest.doc.get("smoke", part.smoke) != part.smoke:
            held = "smoke" if not part.smoke else "full"
            raise MixedCodeError(f"{part.out} holds a {held} release")
        manifest.doc["smoke"] = part.smoke
        manifest.save()

        def job(task_seed: tuple[str, int]) -> None:
            one(manifest, train(*task_seed, part.out, manifest, part.smoke))

        with ThreadPoolExecutor(jobs) as pool:
            list(pool.map(job, [(t, s) for t in part.tasks for s in part.seeds]))
    except MixedCodeError as e:
        print(f"{name}: {e}", file=sys.stderr)
        return None
    manifest.finish_part(time.perf_counter() - t0)
    return manifest


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    add_part_args(ap, "condition", MIN_EPISODES)
    ap.add_argument(
        "--ship", action="store_true", help="ship each task's chosen seed with its card"
    )
    ap.add_argument(
        "--kept", action="store_true", help="print the files to commit between parts, and stop"
    )
    a = ap.parse_args(argv)
    part = part_of(a, MIN_EPISODES, "release")
    if part is None:
        return 2
    if a.kept:
        print("\n".join(str(p) for p in kept_paths(part.out)))
        return 0
    if a.ship and a.smoke:
        print("release: a smoke run ships nothing", file=sys.stderr)
        return 2

    def one(manifest: Manifest, run: Mapping[str, Any]) -> None:
        for condition in CONDITIONS:
            evaluate(run, condition, part.episodes, manifest)

    manifest = run_part(part, a.jobs, one, "release")
    if manifest is None:
        return 2
    headline = report(part.out, manifest.doc, a.draws)
    if a.ship:
        published = ROOT / PUBLISHED
        published.mkdir(parents=True, exist_ok=True)
        for name in ("manifest.json", "results.csv", "results.md", "release.png"):
            shutil.copy(part.out / name, published / name)
        headline["shipped"] = {t: ship(t, manifest.doc) for t in part.tasks}
    print(json.dumps(headline))
    return 0


if __name__ == "__main__":
    sys.exit(main())
