"""The one HTTP client of the policy server (shared.api models, httpx).

Two services talk to the server through it: the robot client asks ``POST
/v1/act`` once per step (the stitched heightmap, whether the gripper holds
something, and the ``state_token`` of the previous answer, ``None`` at the
start of an episode), and the learner pushes each checkpoint with ``PUT
/v1/policy``. The server validates an uploaded file and swaps it in
atomically; a refused file leaves the serving policy as it was. A client
talks to one of the server's named policies (``ApiClientConfig.policy``,
sent as ``?policy=NAME``), or to its default one. Every call is
one request with the configured timeout; a failure raises
:class:`PolicyServerError`. The one retry: a kept-alive connection that the
server closed as the request went out ("disconnected without sending a
response": uvicorn drops idle connections after 5 s, and a cell's step takes
longer) is tried once more on a fresh connection, and counted in
:attr:`ApiClient.retries`.

``act`` sends the heightmap as a raw body (``application/octet-stream``: the
H*W little-endian float32 values, the other fields in ``Deictic-*`` headers,
:func:`raw_act_request`), which the server reads without base64 or JSON; with
a validity mask, a long state token or a server that predates raw bodies (415)
it sends the JSON :class:`shared.api.ActRequest` instead. Either way it can carry how the
cell's previous episode ended (an :class:`shared.api.OutcomeReport`: JSON field
``outcome``, raw header ``Deictic-Outcome``), which the server counts toward that
version's live record and its canary; ``report_outcome`` sends one on its own
(``POST /v1/outcome``), for the last episode of a run.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypeVar

import httpx
import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ValidationError

from shared.api import (
    RAW_TOKEN_BYTES,
    ActResponse,
    ApiError,
    OutcomeReceipt,
    OutcomeReport,
    PolicyInfo,
    PolicyList,
    heightmap_request,
    raw_act_request,
)
from shared.heightmap import Heightmap

POLICY_PATH = "/v1/policy"
M = TypeVar("M", bound=BaseModel)


class PolicyServerError(ApiError):
    """The policy server could not be reached (``status`` None) or refused the call."""

    def __init__(self, call: str, status: int | None, kind: str, detail: Any) -> None:
        super().__init__(kind, detail)
        self.call = call
        """What was asked, e.g. ``PUT http://127.0.0.1:8000/v1/policy``."""
        self.status = status
        """HTTP status, or None when no answer came."""

    def __str__(self) -> str:
        if self.status is None:
            return f"policy server unreachable ({self.call}): {self.detail}"
        return f"policy server answered {self.status} {self.kind} to {self.call}: {self.detail}"


@dataclass(frozen=True)
class ApiClientConfig:
    """Where the policy server is, how long to wait for it and how to authenticate."""

    url: str
    """Base URL, e.g. http://127.0.0.1:8000 (a trailing /v1/policy is dropped)."""
    timeout: float = 30.0
    """Seconds per request."""
    token: str | None = None
    """Bearer token sent with every call (management calls need one); None or empty: no
    header (an empty one is no valid header value)."""
    policy: str | None = None
    """Which of the server's policies to act with, read or publish to; None: its default."""
    raw_body: bool = True
    """``act`` sends the heightmap as a raw float32 body (:func:`raw_act_request`) where it
    can; False: always the JSON :class:`shared.api.ActRequest`."""


class ApiClient:
    """A connection to one policy server."""

    def __init__(self, cfg: ApiClientConfig) -> None:
        self.cfg = cfg
        base = cfg.url.rstrip("/").removesuffix(POLICY_PATH)
        headers = {"Authorization": f"Bearer {cfg.token}"} if cfg.token else None
        self._http = httpx.Client(base_url=base, timeout=cfg.timeout, headers=headers)
        self._which = {"policy": cfg.policy} if cfg.policy is not None else {}
        self._raw = cfg.raw_body
        """Whether ``act`` still sends raw bodies (off after a 415 from an older server)."""
        self.retries = 0
        """Requests sent again after the server closed their kept-alive connection."""

    def act(
        self,
        hm: Heightmap,
        holding: bool,
        state_token: str | None,
        top_k: int = 1,
        valid: NDArray[np.bool_] | None = None,
        outcome: OutcomeReport | None = None,
    ) -> ActResponse:
        """The policy's ``top_k`` best actions for this heightmap and gripper state;
        ``valid`` (observed cells) travels with it when given, and so does ``outcome``,
        how the previous episode ended (counted once per episode id, so a retry may
        send it again).

        A raw body where it can (no mask, a token that fits a header), else JSON; a
        server that answers a raw body with 415 gets JSON from then on.
        """
        token_fits = state_token is None or len(state_token) <= RAW_TOKEN_BYTES
        if self._raw and valid is None and token_fits:
            content, headers = raw_act_request(
                hm.data, hm.pixel_size, hm.origin, holding, state_token, top_k, outcome=outcome
            )
            try:
                return self._call(
                    ActResponse,
                    "POST",
                    "/v1/act",
                    content=content,
                    headers=headers,
                    params=self._which,
                )
            except PolicyServerError as e:
                if e.status != 415:
                    raise
                self._raw = False  # a server that predates raw bodies
        request = heightmap_request(hm, holding, state_token, top_k, valid, outcome)
        # Without a mask or an outcome the body is as it always was, for servers that
        # predate them.
        unset = {k for k, v in (("valid", valid), ("outcome", outcome)) if v is None}
        body = request.model_dump(mode="json", exclude=unset)
        return self._call(ActResponse, "POST", "/v1/act", json=body, params=self._which)

    def report_outcome(self, outcome: OutcomeReport) -> OutcomeReceipt:
        """``POST /v1/outcome``: how an episode ended, on its own (for the last episode of
        a run, which no next ``act`` carries); counted once per episode id."""
        return self._call(
            OutcomeReceipt,
            "POST",
            "/v1/outcome",
            json=outcome.model_dump(mode="json"),
            params=self._which,
        )

    def policy(self) -> PolicyInfo:
        """``GET /v1/policy``: what the policy serves (task, options, heightmap contract)."""
        return self._call(PolicyInfo, "GET", POLICY_PATH, params=self._which)

    def policies(self) -> PolicyList:
        """``GET /v1/policies``: every policy the server serves, by name."""
        return self._call(PolicyList, "GET", "/v1/policies")

    def publish(self, path: str | Path, allow_contract_change: bool = False) -> PolicyInfo:
        """Upload checkpoint ``path`` (``PUT /v1/policy``); the new version's info.

        Needs the server's management token in ``cfg.token``.
        """
        return self._call(
            PolicyInfo,
            "PUT",
            POLICY_PATH,
            content=Path(path).read_bytes(),
            params={
                **self._which,
                **({"allow_contract_change": "true"} if allow_contract_change else {}),
            },
            headers={"Content-Type": "application/octet-stream"},
        )

    def ready(self) -> bool:
        """``GET /readyz``: whether the default policy serves and no part of the server
        has failed (False too when the server cannot be reached)."""
        try:
            return self._http.get("/readyz").status_code == 200
        except httpx.HTTPError:
            return False

    def rollback(self) -> PolicyInfo:
        """``POST /v1/policy/rollback``: serve the version before the current one again.

        Needs the server's management token in ``cfg.token``.
        """
        return self._call(PolicyInfo, "POST", f"{POLICY_PATH}/rollback", params=self._which)

    def _call(self, model: type[M], method: str, path: str, **request: Any) -> M:
        """One request; its 200 answer as ``model``, or PolicyServerError."""
        call = f"{method} {self._http.base_url.join(path)}"
        try:
            try:
                r = self._http.request(method, path, **request)
            except httpx.RemoteProtocolError:  # closed under us: once more, on a new one
                self.retries += 1
                r = self._http.request(method, path, **request)
        except httpx.HTTPError as err:
            raise PolicyServerError(call, None, "unreachable", str(err)) from None
        if r.status_code != 200:
            try:
                body = r.json()
                kind, detail = str(body["error"]), body.get("detail")
            except (ValueError, TypeError, KeyError):
                kind, detail = "bad_response", r.text[:500]
            raise PolicyServerError(call, r.status_code, kind, detail)
        try:
            return model.model_validate_json(r.content)
        except ValidationError as err:
            raise PolicyServerError(call, r.status_code, "bad_response", str(err)) from None

    def close(self) -> None:
        self._http.close()

    def __enter__(self) -> ApiClient:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def publish_checkpoint(
    url: str,
    path: str | Path,
    token: str,
    timeout: float = 60.0,
    allow_contract_change: bool = False,
    policy: str | None = None,
) -> dict[str, Any]:
    """Upload checkpoint ``path`` to the server at ``url``; the new ``GET /v1/policy`` JSON.

    ``token`` is the server's management bearer token; the learner calls this
    as ``fn(url, path, token)`` after each checkpoint. ``policy``: which named
    policy it replaces (a new name adds one); None: the default.
    """
    with ApiClient(ApiClientConfig(url, timeout, token, policy)) as client:
        return client.publish(path, allow_contract_change).model_dump(mode="json")
