"""Peak memory (RSS) of the policy server and of training at block-align stage 8.

Server: ``deictic serve`` as its own process. The baseline in the same run is a
server holding one 100-action policy (5 x 5 positions x 2 orientations x 2
effectors). The measured one holds three versions of a 26,912-action dense
policy: it starts on one, two more are published (``PUT /v1/policy``, kept for
rollback: ``keep_versions`` 3) and each answers ``--requests`` /v1/act
requests. Each server's ``VmRSS`` idle after start and its ``VmHWM`` (peak RSS)
at the end are read from ``/proc``.

Training: ``deictic train --task block-align --no-curriculum --stage 8
--workers 1`` (the recipe's replay: 10,000 transitions) for ``--seconds``,
with every process of its tree sampled each second. We report each process's
peak and the replay's bytes per transition at float32 and float16
(``dqn.replay_maps``), and the learner's projected RSS once replay is full:
its peak plus the rows not yet written (replay's pages are only committed when
a row is written). Writes ``memory.csv`` and ``memory.json`` under ``--out``;
the last line printed is one JSON object.

    python benchmarks/memory.py                     # about 4 minutes
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from run_dirs import deictic_cmd  # noqa: E402
from server_harness import make_checkpoint  # noqa: E402
from server_latency import PS, SHAPE, TOKEN, scene, served  # noqa: E402

from shared.api import act_request  # noqa: E402
from shared.api_client import ApiClient, ApiClientConfig  # noqa: E402
from shared.heightmap import centred_origin  # noqa: E402
from shared.learning.configs import DQNConfig  # noqa: E402
from shared.learning.replay import ReplayBuffer  # noqa: E402
from shared.procfs import resident_mb, status_kb  # noqa: E402
from shared.tables import read_csv, write_csv  # noqa: E402

MB = 1024 * 1024
JSON = {"content-type": "application/json"}


def tree(pid: int) -> list[int]:
    """``pid`` and every descendant."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        for task in Path(f"/proc/{p}/task").glob("*") if Path(f"/proc/{p}").exists() else []:
            with contextlib.suppress(OSError):
                todo += [int(c) for c in (task / "children").read_text().split()]
    return out


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def server_memory(tmp: Path, requests: int) -> list[dict[str, Any]]:
    """Idle and peak RSS of a one-version 100-action server and a three-version
    26,912-action one."""
    body = act_request(scene(), PS, centred_origin(SHAPE, PS), False).model_dump_json().encode()
    small = make_checkpoint(tmp / "small.safetensors", positions=5, orientations=2, seed=0)
    big = [
        make_checkpoint(tmp / f"big{i}.safetensors", positions=29, orientations=16, seed=i, stage=8)
        for i in range(3)
    ]
    rows = []
    arms: tuple[tuple[str, Path, list[Path]], ...] = (
        ("100 actions, 1 version", small, []),
        ("26,912 actions, 3 versions", big[0], big[1:]),
    )
    for name, start, more in arms:
        with (
            served(start, 2, 1) as server,
            ApiClient(ApiClientConfig(server.url, timeout=120.0, token=TOKEN)) as client,
            httpx.Client(base_url=server.url, timeout=60.0) as http,
        ):
            time.sleep(1.0)
            idle = resident_mb(server.pid)
            versions = [client.policy().version]
            for ck in [None, *more]:
                if ck is not None:
                    versions.append(client.publish(ck).version)
                for _ in range(requests):
                    r = http.post("/v1/act", content=body, headers=JSON)
                    r.raise_for_status()
            kept = len(client.policy().history)
            rows.append({
                "what": f"server, {name}",
                "idle_rss_mb": idle,
                "peak_rss_mb": resident_mb(server.pid, peak=True),
                "end_rss_mb": resident_mb(server.pid),
                "versions": len(set(versions)),
                "kept": kept,
            })  # fmt: skip
            print(json.dumps(rows[-1]), flush=True)
    return rows


def training_memory(tmp: Path, seconds: float) -> list[dict[str, Any]]:
    """Peak RSS of each process of a one-worker block-align stage-8 training."""
    out = tmp / "train"
    cmd = [*deictic_cmd(), "train", "--task", "block-align", "--no-curriculum", "--stage", "8"]
    cmd += ["--workers", "1", "--episodes", "100000", "--threads", "1", "--out", str(out)]
    cmd += ["--no-progress"]
    with open(tmp / "train.log", "w") as log:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=log)
    peaks: dict[int, int] = {}
    names: dict[int, str] = {}
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < seconds and proc.poll() is None:
            for p in tree(proc.pid):
                hwm = status_kb(p, "VmHWM")
                if hwm:
                    peaks[p] = max(peaks.get(p, 0), hwm)
                    names.setdefault(p, cmdline(p))
            time.sleep(1.0)
    finally:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(120)
        except subprocess.TimeoutExpired:
            proc.kill()
    # 130: the graceful stop after SIGTERM (outputs written), as after Ctrl-C.
    if proc.returncode not in (0, 130, -signal.SIGTERM, 128 + signal.SIGTERM):
        raise RuntimeError(f"training exited {proc.returncode}: see {tmp / 'train.log'}")
    rows = []
    for p, kb in sorted(peaks.items()):
        cmd_p = names[p]
        role = "worker" if " worker" in cmd_p else ("learner" if p == proc.pid else "other")
        if "zenohd" in cmd_p or " router" in cmd_p:
            role = "router"
        rows.append({"what": f"training, {role} (pid {p})", "peak_rss_mb": round(kb / 1024, 1),
                     "command": cmd_p[:160]})  # fmt: skip
        print(json.dumps(rows[-1]), flush=True)
    return rows


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--requests", type=int, default=20, help="/v1/act requests per version")
    ap.add_argument("--seconds", type=float, default=150.0, help="training time sampled")
    ap.add_argument("--out", type=Path, default=Path("benchmarks/out/memory"))
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="memory-bench-"))
    rows = server_memory(tmp, a.requests)
    rows += training_memory(tmp, a.seconds)
    capacity = DQNConfig().buffer_size
    row_bytes = {
        maps: ReplayBuffer(1, SHAPE, None, maps).row_nbytes for maps in ("float32", "float16")
    }
    learner = max(
        (r["peak_rss_mb"] for r in rows if r["what"].startswith("training, learner")), default=0
    )
    learner_log = read_csv(tmp / "train" / "learner.csv")
    written = int(float(learner_log[-1]["env_steps"])) if learner_log else 0
    a.out.mkdir(parents=True, exist_ok=True)
    write_csv(a.out / "memory.csv", [{k: v for k, v in r.items() if k != "command"} for r in rows])
    server = {r["what"]: r for r in rows if r["what"].startswith("server")}
    small = next(iter(server.values()))
    big = list(server.values())[-1]
    head: dict[str, Any] = {
        "server_100_actions_idle_mb": small["idle_rss_mb"],
        "server_100_actions_peak_mb": small["peak_rss_mb"],
        "server_26912_actions_3_versions_peak_mb": big["peak_rss_mb"],
        "server_peak_over_baseline": round(big["peak_rss_mb"] / small["peak_rss_mb"], 2),
        "training_peaks_mb": {
            r["what"]: r["peak_rss_mb"] for r in rows if r["what"].startswith("training")
        },
        "replay_bytes_per_transition": row_bytes,
        "replay_capacity": capacity,
        "replay_rows_written": written,
        "learner_projected_full_replay_mb": {
            maps: round(learner + max(capacity - written, 0) * b / MB, 1)
            for maps, b in row_bytes.items()
        },
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
    }  # fmt: skip
    (a.out / "memory.json").write_text(json.dumps(head, indent=1) + "\n")
    print(json.dumps(head))


if __name__ == "__main__":
    main()
