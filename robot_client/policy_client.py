"""The HTTP client of the policy server's ``POST /v1/act`` (shared.api models, httpx).

One request per step: the stitched heightmap, whether the gripper holds
something, and the ``state_token`` of the previous answer (``None`` at the
start of an episode); the answer is the action to execute and the token to
send next time.
"""

from __future__ import annotations

from dataclasses import dataclass

import httpx

from shared.api import ActResponse, PolicyInfo, heightmap_request
from shared.heightmap import Heightmap


class PolicyServerError(RuntimeError):
    """The server could not be reached or refused the request."""


@dataclass(frozen=True)
class PolicyClientConfig:
    """Where the policy server is and how long to wait for it."""

    url: str
    """Base URL, e.g. http://127.0.0.1:8000."""
    timeout: float = 30.0
    """Seconds per request."""


class PolicyClient:
    """A connection to one policy server."""

    def __init__(self, cfg: PolicyClientConfig) -> None:
        self.cfg = cfg
        self._http = httpx.Client(base_url=cfg.url.rstrip("/"), timeout=cfg.timeout)

    def act(
        self, hm: Heightmap, holding: bool, state_token: str | None, top_k: int = 1
    ) -> ActResponse:
        """The policy's ``top_k`` best actions for this heightmap and gripper state."""
        body = heightmap_request(hm, holding, state_token, top_k).model_dump(mode="json")
        try:
            r = self._http.post("/v1/act", json=body)
        except httpx.HTTPError as err:
            raise PolicyServerError(f"policy server {self.cfg.url} unreachable: {err}") from None
        if r.status_code != 200:
            raise PolicyServerError(
                f"policy server answered {r.status_code} to /v1/act: {r.text[:500]}"
            )
        return ActResponse.model_validate_json(r.content)

    def policy(self) -> PolicyInfo:
        """``GET /v1/policy``: what the server is serving (task, options, heightmap contract)."""
        try:
            r = self._http.get("/v1/policy")
        except httpx.HTTPError as err:
            raise PolicyServerError(f"policy server {self.cfg.url} unreachable: {err}") from None
        if r.status_code != 200:
            raise PolicyServerError(
                f"policy server answered {r.status_code} to /v1/policy: {r.text[:500]}"
            )
        return PolicyInfo.model_validate_json(r.content)

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> PolicyClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
