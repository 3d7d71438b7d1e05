"""The canary (server.canary): live success per policy version from the cell's outcome
reports, counted once per episode id, and the automatic rollback of a worse new version.

The statistics are checked as pure functions (the exact false-rollback rate of the
default rule, seeded streams through the book); the wire, the counting and the rollback
on the real app (FastAPI's TestClient, real checkpoints, a store directory) and, for
``ApiClient``, on a real uvicorn server.
"""

from __future__ import annotations

import json
import logging
import math
import random
import threading
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient
from server_harness import TOKEN, make_checkpoint, serve, settings

from server.app import create_app
from server.canary import CanaryRule, OutcomeBook, fisher_worse, rollback_chance
from server.settings import ServerSettings
from shared.api import (
    OUTCOME_HEADER,
    OUTCOME_RESULT_HEADER,
    OutcomeReport,
    PolicyInfo,
    act_request,
    encode_npy,
    raw_act_request,
)
from shared.api_client import ApiClient, ApiClientConfig
from shared.heightmap import Heightmap, centred_origin
from shared.net import wait_for

AUTH = {"Authorization": f"Bearer {TOKEN}"}
PS = 0.005
ORIGIN = centred_origin((100, 100), PS)
RULE = ServerSettings().canary_rule()
"""The default rule (window 50, min_episodes 10, alpha 0.005)."""


def scene() -> np.ndarray:
    hm = np.zeros((100, 100), np.float32)
    hm[40:50, 45:55] = 0.04
    return hm


def report(version: str, episode: str, success: bool, source: str = "judge") -> OutcomeReport:
    return OutcomeReport(
        episode=episode,
        policy_version=version,
        success=success,
        label_source=source,  # type: ignore[arg-type]
    )


# -- the statistics -------------------------------------------------------------------------


def test_fisher_worse_is_the_hypergeometric_lower_tail() -> None:
    # 0 of 5 against 5 of 5: the one table of 10 outcomes with every success in the baseline.
    assert fisher_worse(0, 5, 5, 5) == pytest.approx(1 / math.comb(10, 5))
    assert fisher_worse(5, 5, 0, 5) == 1.0  # nothing can be lower than all successes
    # Hand count: 1 of 4 against 3 of 4 (4 successes in 8, 4 drawn): P(X <= 1).
    tail = sum(math.comb(4, x) * math.comb(4, 4 - x) for x in (0, 1)) / math.comb(8, 4)
    assert fisher_worse(1, 4, 3, 4) == pytest.approx(tail)
    # A better candidate is never "worse": p grows with its successes.
    ps = [fisher_worse(s, 20, 14, 50) for s in range(21)]
    assert ps == sorted(ps) and ps[-1] == 1.0


def test_the_default_rule_rarely_rolls_back_a_version_as_good_and_catches_a_drop() -> None:
    assert (RULE.enabled, RULE.window, RULE.min_episodes, RULE.alpha) == (True, 50, 10, 0.005)
    # False rollback: a candidate of the same true rate as its baseline (50 outcomes) is
    # rolled back within the window with at most 1.3 % chance, whatever the rate.
    false = {p: rollback_chance(RULE, p, p) for p in (0.1, 0.3, 0.5, 0.7, 0.8, 0.9, 0.95)}
    assert max(false.values()) < 0.0135, false
    assert false[0.9] < 0.008 and false[0.95] < 0.004, false
    # Power within the window: a real drop is caught.
    assert rollback_chance(RULE, 0.9, 0.5) > 0.97
    assert rollback_chance(RULE, 0.8, 0.5) > 0.75
    assert rollback_chance(RULE, 0.9, 0.0) == pytest.approx(1.0)
    # 0 of 10 after 45 of 50 is already far below alpha: rolled back at the 10th outcome.
    assert fisher_worse(0, 10, 45, 50) == pytest.approx(3003 / math.comb(60, 10))  # 4e-8


def feed(book: OutcomeBook, version: str, outcomes: list[bool], tag: str) -> list[bool]:
    """Report ``outcomes`` for ``version``; whether a rollback was due after each."""
    dues = []
    for i, ok in enumerate(outcomes):
        assert book.report(report(version, f"{tag}-{i}", ok)) == "counted"
        dues.append(book.due() is not None)
    return dues


def test_a_version_as_good_passes_its_window_over_seeded_streams() -> None:
    old, new = "a" * 16, "b" * 16
    rolled = 0
    for seed in range(200):
        rng = random.Random(seed)
        book = OutcomeBook(RULE)
        book.swapped(old, None, False)
        feed(book, old, [rng.random() < 0.8 for _ in range(50)], f"old{seed}")
        book.swapped(new, old, True)
        dues = feed(book, new, [rng.random() < 0.8 for _ in range(400)], f"new{seed}")
        if any(dues):
            rolled += 1
            assert dues.index(True) < RULE.window  # only ever within the window
            continue
        verdict = book.record(new).canary  # type: ignore[union-attr]
        assert verdict is not None and verdict.state == "passed"
        assert verdict.episodes == RULE.window  # tested over its window, then never again
    # The exact rate is 1.07 % (2.1 of 200 expected); 8 or more has chance < 0.2 %.
    assert rolled < 8, rolled


def test_the_book_reads_back_what_it_wrote() -> None:
    old, new = "a" * 16, "b" * 16
    book = OutcomeBook(RULE)
    book.swapped(old, None, False)
    feed(book, old, [True] * 30, "o")
    book.swapped(new, old, True)
    feed(book, new, [False] * 3, "n")
    _, raw = book.dump()
    again = OutcomeBook(RULE)
    again.load(raw)
    assert again.live() == book.live()
    assert again.report(report(new, "n-1", False)) == "duplicate"
    # An unreadable file starts an empty book (logged), never a failed start.
    broken = OutcomeBook(RULE)
    broken.load(b'{"format": 2}')
    assert broken.live() == []


# -- the server -----------------------------------------------------------------------------


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("canary")
    return {
        "a": make_checkpoint(d / "a.safetensors", seed=0),
        "b": make_checkpoint(d / "b.safetensors", seed=1),
    }


def app(ckpt: Path, **overrides: object) -> TestClient:
    """A TestClient of the real app serving ``ckpt`` (enter it to run the lifespan)."""
    return TestClient(create_app(settings(ckpt, **overrides)))


def upload(c: TestClient, ckpt: Path) -> str:
    r = c.put("/v1/policy", content=ckpt.read_bytes(), headers=AUTH)
    assert r.status_code == 200, r.text
    version: str = r.json()["version"]
    return version


def act(c: TestClient, outcome: OutcomeReport | None, raw: bool = False) -> tuple[str, str]:
    """One /v1/act carrying ``outcome`` (JSON or raw body); (answering version, result)."""
    if raw:
        content, headers = raw_act_request(scene(), PS, ORIGIN, False, outcome=outcome)
        r = c.post("/v1/act", content=content, headers=headers)
    else:
        body = act_request(scene(), PS, ORIGIN, False, outcome=outcome)
        r = c.post("/v1/act", json=body.model_dump(mode="json"))
    assert r.status_code == 200, r.text
    return r.json()["policy_version"], r.headers.get(OUTCOME_RESULT_HEADER, "")


def post_outcome(c: TestClient, outcome: OutcomeReport) -> str:
    r = c.post("/v1/outcome", json=outcome.model_dump(mode="json"))
    assert r.status_code == 200, r.text
    result: str = r.json()["result"]
    return result


def policy(c: TestClient) -> PolicyInfo:
    return PolicyInfo.model_validate_json(c.get("/v1/policy").content)


def records(c: TestClient) -> dict[str, tuple[int, int]]:
    """(episodes, successes) of each version's live record."""
    return {r.version: (r.episodes, r.successes) for r in policy(c).live}


def test_outcomes_count_per_version_once_per_episode(ckpts: dict[str, Path]) -> None:
    with app(ckpts["a"]) as c:
        a = policy(c).version
        assert records(c) == {a: (0, 0)}
        assert act(c, report(a, "cell-1/run-1/0", True)) == (a, "counted")
        assert act(c, report(a, "cell-1/run-1/1", False), raw=True) == (a, "counted")
        # The same episode again, by either body or the endpoint, counts once.
        assert act(c, report(a, "cell-1/run-1/1", False), raw=True)[1] == "duplicate"
        assert act(c, report(a, "cell-1/run-1/1", True))[1] == "duplicate"
        assert post_outcome(c, report(a, "cell-1/run-1/0", True)) == "duplicate"
        assert act(c, None)[1] == ""  # no report, no result header
        # Multipart: the report is the form field outcome, its JSON.
        fields = {"pixel_size": str(PS), "origin_x": str(ORIGIN[0]), "origin_y": str(ORIGIN[1])}
        fields |= {
            "holding": "false",
            "outcome": report(a, "cell-1/run-1/1", True).model_dump_json(),
        }
        files = {"heightmap": ("hm.npy", encode_npy(scene()), "application/octet-stream")}
        r = c.post("/v1/act", data=fields, files=files)
        assert r.status_code == 200 and r.headers[OUTCOME_RESULT_HEADER] == "duplicate", r.text
        assert records(c) == {a: (2, 1)}
        b = upload(c, ckpts["b"])
        # A report for the version no longer served still counts toward it.
        assert act(c, report(a, "cell-1/run-1/2", True, "operator")) == (b, "counted")
        assert post_outcome(c, report(b, "cell-1/run-1/3", True)) == "counted"
        assert act(c, report("0" * 16, "cell-1/run-1/4", True))[1] == "unknown_version"
        info = policy(c)
        assert records(c) == {a: (3, 2), b: (1, 1)}
        rec_a, rec_b = info.live  # the most recently serving last
        assert rec_a.labels == {"judge": 2, "operator": 1} and rec_a.rate == pytest.approx(2 / 3)
        lo, hi = rec_a.interval
        assert 0 < lo < 2 / 3 < hi < 1
        assert rec_a.canary is None  # the first version was compared with nothing
        assert rec_b.canary is not None and rec_b.canary.state == "watching"
        assert (rec_b.canary.baseline, rec_b.canary.episodes) == (a, 1)
        # A management rollback ends the watch before a decision; the records stay.
        assert c.post("/v1/policy/rollback", headers=AUTH).json()["version"] == a
        info = policy(c)
        assert records(c) == {a: (3, 2), b: (1, 1)} and info.canary_rollback is None
        verdict = {r.version: r for r in info.live}[b].canary
        assert verdict is not None and verdict.state == "replaced"
        # The per-version records appear in the listing too, and in the metrics.
        assert c.get("/v1/policies").json()["policies"]["default"]["live"][-1]["episodes"] == 3
        text = c.get("/metrics").text
        assert 'deictic_outcomes_total{policy="default",result="duplicate"} 4.0' in text


def test_a_bad_version_is_rolled_back_within_the_window_and_says_why(
    ckpts: dict[str, Path], tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    store = tmp_path / "store"
    with app(ckpts["a"], store_dir=store) as c:
        a = policy(c).version
        for i in range(50):  # 45 of 50 on the good version
            assert post_outcome(c, report(a, f"a-{i}", i % 10 != 0)) == "counted"
        b = upload(c, ckpts["b"])
        assert policy(c).live[-1].canary.state == "watching"  # type: ignore[union-attr]
        caplog.set_level(logging.INFO, logger="deictic.server")
        served = []
        for i in range(RULE.window):
            # The request that reports the deciding outcome is answered (by b), not failed.
            version, result = act(c, report(b, f"b-{i}", False), raw=i % 2 == 1)
            assert result == "counted"
            served.append(version)
            if policy(c).version == a:
                break
        # Rolled back at b's 10th failure (0/10 against 45/50: p = 4e-8), well within 50.
        assert served == [b] * RULE.min_episodes
        info = policy(c)
        assert info.version == a and info.history == [a]
        assert info.canary_rollback is not None
        assert (info.canary_rollback.from_version, info.canary_rollback.to_version) == (b, a)
        reason = info.canary_rollback.reason
        assert "0/10 successes against 45/50" in reason and "Fisher" in reason, reason
        verdict = {r.version: r for r in info.live}[b].canary
        assert verdict is not None and verdict.state == "rolled_back"
        assert verdict.reason == reason and verdict.p_value is not None
        assert verdict.p_value < RULE.alpha
        logged = [r for r in caplog.records if r.getMessage() == "canary rolled back"]
        assert len(logged) == 1 and logged[0].reason == reason  # type: ignore[attr-defined]
        assert act(c, report(b, "b-late", False)) == (a, "counted")  # late, still b's
        assert "deictic_canary_rollbacks_total" in c.get("/metrics").text
        before = policy(c)
    # The records and the rollback's reason are kept with the store across a restart.
    assert json.loads((store / "outcomes.json").read_text())["format"] == 1
    with app(ckpts["a"], store_dir=store) as c:
        after = policy(c)
        assert after.version == a
        assert after.live == before.live and after.canary_rollback == before.canary_rollback
        assert act(c, report(b, "b-3", False))[1] == "duplicate"


def test_a_version_as_good_is_not_rolled_back_over_a_long_stream(
    ckpts: dict[str, Path],
) -> None:
    rng = random.Random(2027)
    with app(ckpts["a"]) as c:
        a = policy(c).version
        for i in range(50):
            post_outcome(c, report(a, f"a-{i}", rng.random() < 0.85))
        b = upload(c, ckpts["b"])
        for i in range(300):
            post_outcome(c, report(b, f"b-{i}", rng.random() < 0.85))
            if i == RULE.window - 1:
                verdict = policy(c).live[-1].canary
                assert verdict is not None and verdict.state == "passed", verdict
        info = policy(c)
        assert info.version == b and info.canary_rollback is None
        assert records(c)[b][0] == 300
        verdict = info.live[-1].canary
        assert verdict is not None and verdict.state == "passed"
        assert verdict.episodes == RULE.window  # judged over its window only


def test_the_canary_off_counts_but_never_rolls_back(ckpts: dict[str, Path]) -> None:
    with app(ckpts["a"], canary=False) as c:
        a = policy(c).version
        for i in range(20):
            post_outcome(c, report(a, f"a-{i}", True))
        b = upload(c, ckpts["b"])
        for i in range(20):
            post_outcome(c, report(b, f"b-{i}", False))
        info = policy(c)
        assert info.version == b and records(c) == {a: (20, 20), b: (20, 0)}
        assert info.live[-1].canary is None


GOOD = {"episode": "e-1", "policy_version": "0" * 16, "success": True, "label_source": "judge"}
MALFORMED = [
    {k: v for k, v in GOOD.items() if k != "success"},
    {**GOOD, "success": "yes"},
    {**GOOD, "success": 1},
    {**GOOD, "policy_version": "not-a-version"},
    {**GOOD, "policy_version": 7},
    {**GOOD, "episode": ""},
    {**GOOD, "episode": "has space"},
    {**GOOD, "episode": "x" * 200},
    {**GOOD, "label_source": "robot"},
    {**GOOD, "extra": 1},
    "not an object",
]


def test_malformed_outcome_reports_are_refused(ckpts: dict[str, Path]) -> None:
    with app(ckpts["a"]) as c:
        a = policy(c).version
        body = act_request(scene(), PS, ORIGIN, False).model_dump(mode="json")
        content, headers = raw_act_request(scene(), PS, ORIGIN, False)
        for bad in MALFORMED:
            bad = {**bad, "policy_version": a} if isinstance(bad, dict) and "extra" in bad else bad
            text = json.dumps(bad)
            answers = [
                c.post("/v1/act", json={**body, "outcome": bad}),
                c.post("/v1/act", content=content, headers={**headers, OUTCOME_HEADER: text}),
                c.post("/v1/outcome", json=bad),
            ]
            for r in answers:
                assert r.status_code == 422, (bad, r.text)
                out = r.json()
                assert out["error"] == "validation" and out["detail"], (bad, out)
        # A raw header that is not JSON at all, and a report on a policy not served.
        r = c.post("/v1/act", content=content, headers={**headers, OUTCOME_HEADER: "success"})
        assert (r.status_code, r.json()["error"]) == (422, "validation")
        r = c.post("/v1/outcome", params={"policy": "nope"}, json={**GOOD, "policy_version": a})
        assert (r.status_code, r.json()["error"]) == (404, "unknown_policy")
        assert records(c) == {a: (0, 0)}  # nothing refused was counted


def test_api_client_sends_outcomes_in_both_bodies(ckpts: dict[str, Path]) -> None:
    hm = Heightmap(scene(), PS, ORIGIN)
    with serve(ckpts["a"]) as url:
        raw = ApiClient(ApiClientConfig(url))
        js = ApiClient(ApiClientConfig(url, raw_body=False))
        with raw, js:
            a = raw.policy().version
            assert raw.act(hm, False, None).policy_version == a
            raw.act(hm, False, None, outcome=report(a, "r-0", True))
            js.act(hm, False, None, outcome=report(a, "r-1", False))
            receipt = raw.report_outcome(report(a, "r-2", True))
            assert receipt.result == "counted" and receipt.record is not None
            assert (receipt.record.episodes, receipt.record.successes) == (3, 2)
            assert js.report_outcome(report(a, "r-1", True)).result == "duplicate"
            (live,) = raw.policy().live
            assert (live.version, live.episodes, live.successes) == (a, 3, 2)


def test_the_canary_rollback_fails_no_request_in_flight(ckpts: dict[str, Path]) -> None:
    """Four clients act without pause on a real uvicorn server while the reports of a bad
    version make the canary roll it back: every request is answered, by either version."""
    hm = Heightmap(scene(), PS, ORIGIN)
    with serve(ckpts["a"]) as url, ApiClient(ApiClientConfig(url, token=TOKEN)) as cell:
        a = cell.policy().version
        for i in range(20):
            cell.report_outcome(report(a, f"a-{i}", True))
        b = cell.publish(ckpts["b"]).version
        stop = threading.Event()
        seen: list[str] = []
        failures: list[BaseException] = []

        def hammer() -> None:
            with ApiClient(ApiClientConfig(url)) as robot:
                while not stop.is_set():
                    try:
                        seen.append(robot.act(hm, False, None).policy_version)
                    except BaseException as e:  # noqa: BLE001 - every failure is the finding
                        failures.append(e)

        threads = [threading.Thread(target=hammer) for _ in range(4)]
        for t in threads:
            t.start()
        try:
            # The clients are answered by the new version before the reports begin, and
            # by the old one again after the rollback (however slow a loaded host is).
            wait_for("a client answered by the new version", lambda: b in seen, 60, 0.05)
            for i in range(RULE.window):
                cell.act(hm, False, None, outcome=report(b, f"b-{i}", False))
                if cell.policy().version == a:
                    break
            after = len(seen)
            wait_for("a client answered after the rollback", lambda: a in seen[after:], 60, 0.05)
        finally:
            stop.set()
            for t in threads:
                t.join(timeout=30)
        info = cell.policy()
    assert info.version == a and info.canary_rollback is not None
    assert not failures, failures[:3]
    assert b in seen and a in seen[after:], set(seen)


def test_rollback_chance_is_the_rule_simulated() -> None:
    """The exact figure agrees with a simulation of the book (a small rule, many streams)."""
    rule = CanaryRule(True, 12, 4, 0.05)
    exact = rollback_chance(rule, 0.6, 0.6)
    rng = random.Random(5)
    hits, runs = 0, 3000
    for k in range(runs):
        book = OutcomeBook(rule)
        book.swapped("a" * 16, None, False)
        feed(book, "a" * 16, [rng.random() < 0.6 for _ in range(12)], f"o{k}")
        book.swapped("b" * 16, "a" * 16, True)
        hits += any(feed(book, "b" * 16, [rng.random() < 0.6 for _ in range(12)], f"n{k}"))
    se = math.sqrt(exact * (1 - exact) / runs)
    assert abs(hits / runs - exact) < 4 * se + 1e-9, (hits / runs, exact)
