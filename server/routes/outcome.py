"""``POST /v1/outcome``: an episode's outcome on its own, for a cell that ends a run without
a next ``/v1/act`` to carry it (an extension of the contract's routes, docs/server.md).

The report is the ``shared.api.OutcomeReport`` a ``/v1/act`` request carries, counted the
same way (once per episode id, ``?policy=NAME`` as there); the canary's rollback it may
make due runs after the answer has gone. Authorised as ``/v1/act`` is.
"""

from __future__ import annotations

from fastapi import APIRouter, Response
from starlette.background import BackgroundTask

from server.deps import Actor, PolicyName, State
from server.errors import error_docs
from shared.api import OutcomeReceipt, OutcomeReport

router = APIRouter()


@router.post(
    "/v1/outcome",
    summary="report how an episode ended (counted once per episode id)",
    responses=error_docs(400, 401, 404, 413, 422),
    dependencies=[Actor],
    response_model=OutcomeReceipt,
)
async def post_outcome(state: State, name: PolicyName, report: OutcomeReport) -> Response:
    result = state.report(report, name)
    record = state.store_of(name).outcomes.record(report.policy_version)
    body = OutcomeReceipt(result=result, record=record)
    return Response(
        body.model_dump_json(),
        media_type="application/json",
        background=BackgroundTask(state.settle, name),
    )
