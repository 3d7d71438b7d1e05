"""What the heightmap cleaning step (``shared.cleaning.clean_heightmap``) costs.

On block-align's 100 x 100 heightmaps (the 26.9k-action lattice), it times the
function alone on three kinds of map: the fast path's clean render (no mask),
and stitched maps under the ``legacy`` and ``d415`` sensors (with the stitcher's
mask). Then, unless ``--no-server``, ``POST /v1/act`` of the shipped block-align
policy in-process (FastAPI TestClient), with and without a mask, interleaved:
the difference of their p50 is the cleaning step's cost on the server's answer.

Writes ``cleaning.csv`` (one row per timed call) under ``--out`` and prints one
JSON object of the medians as its last line.

    python benchmarks/cleaning.py --out /tmp/cleaning
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from shared.cleaning import clean_heightmap
from shared.stitching import StitchResult, View
from shared.tables import write_csv

if TYPE_CHECKING:
    from shared.tasks.sim_task import SimTask

TASK = "block-align"


Pairs = list[tuple[NDArray[np.float32], NDArray[np.bool_] | None]]
"""(heightmap, mask or None) of one condition, one per seed."""


def stitched(task: SimTask) -> StitchResult:
    """The task's stitched heightmap now, through its sensor, uncleaned."""
    from shared.sim.sensor import sense

    def read(views: list[View]) -> list[View]:
        return sense(views, task.sensor, task.sensor_episode, task.noise_rng)

    return task.scene.stitched_heightmap(sense=read)


def maps(seeds: int) -> dict[str, Pairs]:
    """(heightmap, mask) pairs of each condition, one per seed."""
    from shared.tasks import make_task
    from shared.tasks.sim_task import SimTask

    out: dict[str, Pairs] = {}
    fast = make_task(TASK)
    out["fast-no-mask"] = [(fast.reset(seed=s).heightmap.data, None) for s in range(seeds)]
    fast.close()
    for sensor in ("legacy", "d415"):
        t = make_task(TASK, observation="stitched", sensor=sensor, clean=False)
        assert isinstance(t, SimTask)
        rows: Pairs = []
        for s in range(seeds):
            t.reset(seed=s)
            got = stitched(t)
            rows.append((got.heightmap.data, got.valid))
        out[f"stitched-{sensor}-mask"] = rows
        t.close()
    return out


def time_function(conditions: dict[str, Pairs], reps: int) -> list[dict[str, Any]]:
    rows = []
    for name, pairs in conditions.items():
        for rep in range(reps):
            data, valid = pairs[rep % len(pairs)]
            t0 = time.perf_counter()
            c = clean_heightmap(data, valid)
            ms = (time.perf_counter() - t0) * 1000.0
            rows.append(
                {
                    "what": "clean_heightmap",
                    "condition": name,
                    "rep": rep,
                    "ms": round(ms, 4),
                    "unknown": int((~valid).sum()) if valid is not None else 0,
                    "replaced": c.replaced,
                    "filled": c.filled,
                }
            )
    return rows


def time_server(pairs: Pairs, reps: int) -> list[dict[str, Any]]:
    from fastapi.testclient import TestClient

    from server.app import create_app
    from server.settings import ServerSettings
    from shared.api import act_request
    from shared.heightmap import centred_origin
    from shared.shipped_policies import shipped_policy

    settings = ServerSettings.model_validate(
        {"checkpoint": shipped_policy(TASK), "torch_threads": 1}
    )
    origin = centred_origin((100, 100), 0.005)
    rows = []
    with TestClient(create_app(settings)) as client:
        for rep in range(reps):
            data, valid = pairs[rep % len(pairs)]
            assert valid is not None
            for name, mask in (("no-mask", None), ("mask", valid)):
                body = act_request(data, 0.005, origin, False, None, 1, mask).model_dump(
                    mode="json", exclude={"valid"} if mask is None else None
                )
                t0 = time.perf_counter()
                r = client.post("/v1/act", json=body)
                ms = (time.perf_counter() - t0) * 1000.0
                r.raise_for_status()
                parts = dict(p.split(";dur=") for p in r.headers["server-timing"].split(", "))
                rows.append(
                    {
                        "what": "v1/act",
                        "condition": name,
                        "rep": rep,
                        "ms": round(ms, 4),
                        "parse_ms": float(parts["parse"]),
                    }
                )
    return rows


def p(values: list[float], q: float) -> float:
    return round(float(np.percentile(values, q)), 4)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("results/cleaning"))
    ap.add_argument("--seeds", type=int, default=8, help="maps per condition")
    ap.add_argument("--reps", type=int, default=400, help="timed calls per condition")
    ap.add_argument("--server-reps", type=int, default=100)
    ap.add_argument("--no-server", action="store_true")
    a = ap.parse_args()
    conditions = maps(a.seeds)
    rows = time_function(conditions, a.reps)
    summary: dict[str, Any] = {"task": TASK, "shape": [100, 100], "host": platform.node()}
    for name in conditions:
        ms = [r["ms"] for r in rows if r["condition"] == name]
        summary[f"{name}_p50_ms"] = p(ms, 50)
        summary[f"{name}_p90_ms"] = p(ms, 90)
    if not a.no_server:
        server = time_server(conditions["stitched-d415-mask"], a.server_reps)
        rows += server
        for name in ("no-mask", "mask"):
            ms = [r["ms"] for r in server if r["condition"] == name]
            parse = [r["parse_ms"] for r in server if r["condition"] == name]
            summary[f"act_{name}_p50_ms"] = p(ms, 50)
            summary[f"act_{name}_parse_p50_ms"] = p(parse, 50)
        summary["act_mask_cost_p50_ms"] = round(
            summary["act_mask_p50_ms"] - summary["act_no-mask_p50_ms"], 4
        )
    a.out.mkdir(parents=True, exist_ok=True)
    fields = ("what", "condition", "rep", "ms", "unknown", "replaced", "filled", "parse_ms")
    write_csv(a.out / "cleaning.csv", [{k: r.get(k, "") for k in fields} for r in rows], fields)
    print(json.dumps(summary), flush=True)


if __name__ == "__main__":
    main()
