"""Issue 27's robustness figures, on the release harness: every Table 2 task's release
seeds through server and UR5 twin on the sealed final split, under each robustness axis
alone and all of them combined.

It opens the release folder (``benchmarks/release.py --out``; the same manifest, so
one code hash for the release and its robustness figures), trains or reuses each
seed exactly as the release does, and runs ``deictic serve`` + ``deictic robot
--backend sim --split final --off-lattice`` with each axis's flags (``AXES``),
``--episodes`` (>= 100) per seed and axis, on the same final-stream episode seeds
as the release's own off-lattice figure, which is each axis's nominal. Results go
into the manifest under ``<task>/seed<S>/axis:<name>``.

From the manifest alone it writes ``robustness.csv`` and ``robustness.md``
(per task and axis: the mean over seeds with the two-level bootstrap interval,
the worst seed, the nominal figure, the drop in points and whether it is within
the issue's margin: 5 points alone, 10 combined), ``robustness.png`` (drops per
axis), and ``failures/<axis>.png``: for each axis a typical failure (the most
common way its episodes failed, on the first seed that shows it): the heightmap
the step sent, the pose the policy chose and what went wrong. The last stdout
line is one JSON object of headline figures.

    python benchmarks/robustness.py --out benchmarks/out/release      # after the release
    python benchmarks/robustness.py --smoke --out /tmp/release-smoke   # tiny budget
"""

from __future__ import annotations

import argparse
import json
from collections import Counter
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import release
from release import TASKS, Manifest, evaluate

from shared.stats import over_seeds
from shared.tables import read_csv, write_csv

OFF = ("--off-lattice",)
AXES: dict[str, tuple[str, ...]] = {
    "sensor-d415": (*OFF, "--sensor", "d415"),
    "sensor-d435": (*OFF, "--sensor", "d435"),
    "calibration": (*OFF, "--sensor", "calibration"),
    "distractors": (*OFF, "--distractors", "2"),
    "unseen": (*OFF, "--objects", "unseen"),
    "size": (*OFF, "--size-jitter", "0.15"),
    "combined": (
        *OFF, "--sensor", "d435-miscalibrated", "--distractors", "2",
        "--objects", "unseen", "--size-jitter", "0.15",
    ),
}  # fmt: skip
"""Issue 27's axes as ``deictic robot`` flags: each sensor preset, calibration error at
3 mm and 1 degree, 2 distractors, unseen objects, size +-15 %, and all combined."""
MARGIN = {"combined": 10.0}
"""Points an axis may cost against the nominal figure (default 5)."""
MIN_EPISODES = 100
"""Episodes per seed and axis below which a run is a smoke run."""
NOMINAL = "off_lattice"
"""The release condition each axis is measured against."""


def conditions() -> dict[str, tuple[str, ...]]:
    """Manifest condition names (``axis:<name>``) to their robot flags."""
    return {f"axis:{name}": flags for name, flags in AXES.items()}


# -- failures -------------------------------------------------------------------------


def failure_class(steps: Sequence[Mapping[str, str]], max_steps: int) -> tuple[str, int]:
    """How a failed episode went wrong, and the step that shows it: the first step that
    held a distractor, a pick that closed on nothing, an answer the cell could not
    execute, a place after which the episode did not end solved, else the step limit."""
    for r in steps:
        if r.get("held") == "distractor":
            return "held a distractor", int(r["step"])
    for r in steps:
        if r["executed"] == "False" or r["rank"] == "-1":
            return "no executable answer", int(r["step"])
    for r in steps:
        if r["action"] == "pick" and r["executed"] == "True" and r["holding"] == "False":
            return "grasp closed on nothing", int(r["step"])
    places = [r for r in steps if r["action"] == "place" and r["executed"] == "True"]
    if places and len(steps) < max_steps:
        return "placed wrong, scene unsolvable", int(places[-1]["step"])
    if places:
        return "out of steps after a wrong place", int(places[-1]["step"])
    return "out of steps", int(steps[-1]["step"])


def typical_failure(results: Sequence[Mapping[str, Any]]) -> dict[str, Any] | None:
    """The most common failure class over ``results`` (one axis, every seed), and the
    first failed episode of that class: its result, episode, step and class."""
    found: list[dict[str, Any]] = []
    for res in sorted(results, key=lambda r: int(r["seed"])):
        eps = read_csv(Path(str(res["episodes_csv"])))
        steps = read_csv(Path(str(res["steps_csv"])))
        longest = max((int(e["steps"]) for e in eps), default=0)
        for e in eps:
            if e["success"] == "True":
                continue
            mine = [s for s in steps if s["episode"] == e["episode"]]
            if mine:
                why, step = failure_class(mine, longest)
                found.append(
                    {"result": res, "episode": int(e["episode"]), "step": step, "why": why}
                )
    if not found:
        return None
    counts = Counter(f["why"] for f in found)
    why = counts.most_common(1)[0][0]
    first = next(f for f in found if f["why"] == why)
    return {**first, "share": counts[why] / len(found), "failures": len(found)}


def failure_picture(axis: str, task: str, failure: Mapping[str, Any], path: Path) -> None:
    """The failing step's picture (heightmap, chosen pose) under a caption saying what
    went wrong."""
    from PIL import Image, ImageDraw

    res = failure["result"]
    folder = Path(str(res["steps_csv"])).parent / "heightmaps"
    step = folder / f"episode{failure['episode']:03d}_step{failure['step']:02d}.png"
    base = Image.open(step).convert("RGB")
    bar = 46
    out = Image.new("RGB", (base.width, base.height + bar), "white")
    out.paste(base, (0, bar))
    d = ImageDraw.Draw(out)
    d.text(
        (6, 4),
        f"{task}, axis {axis}, seed {res['seed']}, episode {failure['episode']}",
        fill="black",
    )
    share = f"{failure['share']:.0%} of {failure['failures']} failures"
    d.text((6, 24), f"what went wrong: {failure['why']} ({share})", fill="darkred")
    path.parent.mkdir(parents=True, exist_ok=True)
    out.save(path)


# -- the report -----------------------------------------------------------------------


def table(doc: Mapping[str, Any], draws: int) -> list[dict[str, object]]:
    """One row per task and axis: mean over seeds, interval, worst seed, nominal, drop."""
    results: Mapping[str, Mapping[str, Any]] = doc["results"]
    rows: list[dict[str, object]] = []
    for task in TASKS:
        nominal_runs = [
            r for r in results.values() if (r["task"], r["condition"]) == (task, NOMINAL)
        ]
        nominal = None
        if nominal_runs:
            per = [release.seed_measures(task, r)["success"] for r in nominal_runs]
            nominal = over_seeds(per, draws).mean
        for axis in AXES:
            mine = [
                r for r in results.values() if (r["task"], r["condition"]) == (task, f"axis:{axis}")
            ]
            if not mine:
                continue
            per_seed = [
                release.seed_measures(task, r)["success"]
                for r in sorted(mine, key=lambda r: r["seed"])
            ]
            s = over_seeds(per_seed, draws)
            drop = None if nominal is None else round(100 * (nominal - s.mean), 1)
            margin = MARGIN.get(axis, 5.0)
            rows.append(
                {
                    "task": task, "axis": axis, "mean": round(s.mean, 4),
                    "ci95_low": round(s.low, 4), "ci95_high": round(s.high, 4),
                    "worst_seed": s.worst_seed, "worst": round(s.worst, 4),
                    "seeds": len(per_seed), "trials": s.trials,
                    "nominal": None if nominal is None else round(nominal, 4),
                    "drop_points": drop, "margin_points": margin,
                    "within": None if drop is None else drop <= margin,
                    "code_hash": doc["code_hash"],
                }
            )  # fmt: skip
    return rows


def markdown(rows: Sequence[Mapping[str, object]], doc: Mapping[str, Any]) -> str:
    cols = ("task", "axis", "mean", "ci95", "worst", "nominal", "drop_points", "within")
    lines = [
        f"# Robustness on code {str(doc['code_hash'])[:12]} (commit {doc['commit']})",
        "",
        "Made by benchmarks/robustness.py from the release manifest; split final, UR5 twin "
        "through deictic serve, objects at continuous poses. ci95: two-level bootstrap over "
        "seeds and episodes; nominal: the release's own off-lattice figure; drop in points "
        "(margin 5 alone, 10 combined).",
        "",
    ]
    plain = ("task", "axis", "mean", "nominal", "drop_points", "within")
    return "\n".join(lines + release.md_table(cols, rows, plain)) + "\n"


def plot(rows: Sequence[Mapping[str, object]], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    tasks = list(dict.fromkeys(str(r["task"]) for r in rows))
    axes = [a for a in AXES if any(r["axis"] == a for r in rows)]
    fig, ax = plt.subplots(figsize=(max(5.0, 1.3 * len(axes)), 3.6))
    width = 0.8 / max(len(tasks), 1)
    for j, task in enumerate(tasks):
        xs, ys = [], []
        for i, a in enumerate(axes):
            r = next((r for r in rows if (r["task"], r["axis"]) == (task, a)), None)
            if r is not None and r["drop_points"] is not None:
                xs.append(i + (j - (len(tasks) - 1) / 2) * width)
                ys.append(float(str(r["drop_points"])))
        ax.bar(xs, ys, width, label=task, color=f"C{j}")
    for i, a in enumerate(axes):
        ax.plot([i - 0.4, i + 0.4], [MARGIN.get(a, 5.0)] * 2, "k--", lw=0.8)
    ax.set_xticks(range(len(axes)), axes, rotation=15)
    ax.set_ylabel("drop from nominal (points)")
    ax.set_title("robustness: final split, UR5 twin; dashes: the margin")
    ax.legend(fontsize=7, ncol=2)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def report(out: Path, doc: Mapping[str, Any], draws: int) -> dict[str, object]:
    rows = table(doc, draws)
    if rows:
        write_csv(out / "robustness.csv", rows)
        (out / "robustness.md").write_text(markdown(rows, doc))
        plot(rows, out / "robustness.png")
    pictures: dict[str, str] = {}
    for axis in AXES:
        mine = [r for r in doc["results"].values() if r["condition"] == f"axis:{axis}"]
        for task in TASKS:
            f = typical_failure([r for r in mine if r["task"] == task])
            if f is not None:
                path = out / "failures" / f"{axis}.png"
                failure_picture(axis, task, f, path)
                pictures[axis] = f"{path} ({task}: {f['why']})"
                break
    head: dict[str, object] = {"code_hash": doc["code_hash"], "commit": doc["commit"]}
    for r in rows:
        head[f"{r['task']}/{r['axis']}"] = {
            "mean": r["mean"], "drop_points": r["drop_points"], "within": r["within"],
        }  # fmt: skip
    head["all_within"] = bool(rows) and all(r["within"] is True for r in rows)
    head["failures"] = pictures
    return head


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    release.add_part_args(ap, "axis", MIN_EPISODES)
    ap.add_argument("--axes", nargs="+", choices=list(AXES), default=list(AXES))
    a = ap.parse_args(argv)
    part = release.part_of(a, MIN_EPISODES, "robustness")
    if part is None:
        return 2
    nominal_episodes = 2 if part.smoke else release.MIN_EPISODES
    axes = conditions()
    chosen = {f"axis:{x}": axes[f"axis:{x}"] for x in a.axes}

    def one(manifest: Manifest, run: Mapping[str, Any]) -> None:
        evaluate(run, NOMINAL, nominal_episodes, manifest)  # the nominal: reused if there
        for condition in chosen:
            evaluate(run, condition, part.episodes, manifest, chosen)

    manifest = release.run_part(part, a.jobs, one, "robustness")
    if manifest is None:
        return 2
    print(json.dumps(report(part.out, manifest.doc, a.draws)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
