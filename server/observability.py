"""Prometheus metrics (one registry per app, no globals) and JSON log lines."""

from __future__ import annotations

import json
import logging
import time
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

LATENCY_BUCKETS = (0.005, 0.01, 0.02, 0.03, 0.05, 0.075, 0.1, 0.15, 0.25, 0.5, 1.0, 2.5, 5.0)


class Metrics:
    """The server's counters, histogram and gauges, in their own registry."""

    def __init__(self) -> None:
        self.registry = CollectorRegistry()
        self.requests = Counter(
            "deictic_requests",
            "HTTP requests by route, method and status",
            ["route", "method", "status"],
            registry=self.registry,
        )
        self.latency = Histogram(
            "deictic_request_seconds",
            "HTTP request latency by route",
            ["route"],
            buckets=LATENCY_BUCKETS,
            registry=self.registry,
        )
        self.errors = Counter(
            "deictic_errors", "error answers by kind", ["kind"], registry=self.registry
        )
        self.batch_states = Histogram(
            "deictic_batch_states",
            "/v1/act states scored per forward pass (server.batching)",
            buckets=(1, 2, 4, 8, 16, 32, 64),
            registry=self.registry,
        )

        # The unlabelled series describe the default policy, as on a single-policy server;
        # the deictic_named_* ones every policy, by name.
        def metric(kind: Any, name: str, text: str, *labels: str) -> Any:
            return kind(name, text, list(labels), registry=self.registry)

        self.policy_serial = metric(
            Gauge, "deictic_policy_serial", "load number of the default policy's version (0: none)"
        )
        self.policy_info = metric(
            Gauge,
            "deictic_policy_info",
            "1 for the default policy's version digest",
            "version",
            "evaluation",
        )
        self.swaps = metric(
            Counter,
            "deictic_policy_swaps",
            "default policy changes by outcome (swapped, rolled_back, restored, rejected)",
            "outcome",
        )
        self.named_serving = metric(
            Gauge,
            "deictic_named_policy_serial",
            "load number of each policy's serving version",
            "policy",
        )
        self.named_swaps = metric(
            Counter,
            "deictic_named_policy_swaps",
            "policy changes by name and outcome",
            "policy",
            "outcome",
        )
        self.outcomes = metric(
            Counter,
            "deictic_outcomes",
            "episode outcome reports by policy and result (counted, duplicate, unknown_version)",
            "policy",
            "result",
        )
        self.canary_rollbacks = metric(
            Counter,
            "deictic_canary_rollbacks",
            "rollbacks the canary made, by policy (server.canary)",
            "policy",
        )

        self.loop_lag = Gauge(
            "deictic_event_loop_lag_seconds",
            "how late the event loop last ran a callback the monitor thread scheduled",
            registry=self.registry,
        )

    def serving(
        self, policy: str, default: bool, version: str, serial: int, evaluation: str
    ) -> None:
        """Point the gauges of ``policy`` (the ``default`` one?) at the version now serving."""
        self.named_serving.labels(policy=policy).set(serial)
        if default:
            self.policy_info.clear()
            self.policy_info.labels(version=version, evaluation=evaluation).set(1)
            self.policy_serial.set(serial)

    def changed(self, policy: str, default: bool, outcome: str) -> None:
        """Count a change (or a refused one) of ``policy`` (the ``default`` one?)."""
        self.named_swaps.labels(policy=policy, outcome=outcome).inc()
        if default:
            self.swaps.labels(outcome=outcome).inc()


_RESERVED = set(vars(logging.LogRecord("", 0, "", 0, "", None, None))) | {"message", "asctime"}


class JsonFormatter(logging.Formatter):
    """One JSON object per line: time, level, logger, message and any ``extra`` fields."""

    def format(self, record: logging.LogRecord) -> str:
        out: dict[str, Any] = {
            "ts": round(record.created, 3),
            "time": time.strftime("%Y-%m-%dT%H:%M:%S", time.gmtime(record.created)),
            "level": record.levelname.lower(),
            "logger": record.name,
            "msg": record.getMessage(),
        }
        for k, v in vars(record).items():
            if k not in _RESERVED and not k.startswith("_"):
                out[k] = v
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str)


def configure_json_logging(level: str) -> None:
    """Send every logger (uvicorn's included) through one JSON handler on stderr."""
    handler = logging.StreamHandler()
    handler.setFormatter(JsonFormatter())
    root = logging.getLogger()
    root.handlers[:] = [handler]
    root.setLevel(level.upper())
    for name in ("uvicorn", "uvicorn.error", "uvicorn.access"):
        lg = logging.getLogger(name)
        lg.handlers[:] = []
        lg.propagate = True
