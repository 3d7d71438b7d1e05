"""``docker compose up`` with its defaults: how long until block-align reaches stage 3.

The stack of docker-compose.yml as a user runs it (router, learner with the task's
recipe, ``--scale worker=N``, policy server), built and brought up on a real
Docker engine by the live test's harness (tests/compose_harness.py: the engine
installed and started when missing, the image from the local wheelhouse, our
router, the secrets as docs/deploy.md makes them). Nothing of the learner's
command is changed. The learner's control messages, read inside a worker container
every ``--every-s``, give its stage, updates, accepted episodes and epsilon; the
clock starts with ``compose up`` (the image built before).

Writes ``progress.csv`` (t_s, stage, updates, episodes, epsilon), ``progress.png``
and the learner's ``learner.csv``, then takes the stack down (``down -v``) and
prints one JSON object last: the seconds to each stage reached, against the
15-minute figure of the compose issue.

    python benchmarks/compose_learning.py --workers 3 --limit-min 30
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from compose_harness import OUT, compose_stack, docker_engine, run  # noqa: E402
from run_dirs import saved_figure  # noqa: E402

from shared.tables import write_csv  # noqa: E402

FIGURE_S = 15 * 60
"""The compose issue's bar: stage 3 within 15 minutes with 3 workers."""


def plot(out: Path, rows: list[dict[str, float]]) -> None:
    with saved_figure(out, "minutes since the stack was up", "curriculum stage") as ax:
        ax.step([r["t_s"] / 60 for r in rows], [r["stage"] for r in rows], where="post")
        ax.axvline(FIGURE_S / 60, color="grey", ls="--", label="15 min")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workers", type=int, default=3)
    ap.add_argument("--stage", type=int, default=3, help="stop once the learner is here")
    ap.add_argument("--limit-min", type=float, default=30.0)
    ap.add_argument("--every-s", type=float, default=15.0)
    ap.add_argument("--out", type=Path, default=Path("bench_out/compose_learning"))
    a = ap.parse_args()
    a.out.mkdir(parents=True, exist_ok=True)
    rows: list[dict[str, float]] = []
    reached: dict[int, float] = {}
    with (
        tempfile.TemporaryDirectory() as tmp,
        docker_engine(Path(tmp)) as (cli, timings),
        compose_stack(cli, timings, Path(tmp), a.workers) as stack,
    ):
        t0 = stack.up_at  # the clock starts with `compose up`, as a user's does
        while (t := time.monotonic() - t0) < a.limit_min * 60:
            c = stack.control()
            if c:
                stage = int(c.get("stage") or 0)
                row = {"t_s": round(t, 1), "stage": stage, "updates": c["updates"]}
                row |= {"episodes": c["episodes"], "epsilon": c["epsilon"]}
                rows.append(row)
                reached.setdefault(stage, round(t, 1))
                print(json.dumps(row), file=sys.stderr, flush=True)
                if stage >= a.stage:
                    break
            time.sleep(a.every_s)
        learner = stack.containers("learner")[0]
        log = run(["docker", "exec", learner, "cat", f"{OUT}/learner.csv"], check=False)
        (a.out / "learner.csv").write_text(log)
    write_csv(a.out / "progress.csv", rows)
    if rows:
        plot(a.out / "progress.png", rows)
    target = reached.get(a.stage)
    print(
        json.dumps(
            {
                "workers": a.workers,
                "seconds_to_stage": {str(k): v for k, v in sorted(reached.items())},
                f"stage_{a.stage}_s": target,
                "within_15_min": target is not None and target <= FIGURE_S,
                "last": rows[-1] if rows else None,
                "timings_s": timings.marks,
            }
        )
    )


if __name__ == "__main__":
    main()
