"""The live OpenAPI schema: request bodies of the hand-parsed routes and a working example.

``POST /v1/act`` and ``PUT /v1/policy`` parse their bodies themselves, so
their body schemas are declared here. Its example is a complete request built for the *default*
policy's heightmap contract (one 4 cm block on an empty table), with the
answer that policy gives to it; the schema is rebuilt when the version changes.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np
from fastapi import FastAPI
from fastapi.openapi.utils import get_openapi
from numpy.typing import NDArray
from pydantic import BaseModel

from server.scoring import ActInput
from shared.api import ActRequest, ActUpload, act_request
from shared.heightmap import world_to_pixel

if TYPE_CHECKING:
    from server.serving import ServerState

Example = tuple[dict[str, Any], dict[str, Any]]
"""(request JSON, response JSON) of /v1/act for the serving policy."""

ACT_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "application/json": {"schema": {"$ref": "#/components/schemas/ActRequest"}},
            "multipart/form-data": {"schema": {"$ref": "#/components/schemas/ActUpload"}},
            "application/octet-stream": {
                "schema": {
                    "type": "string",
                    "format": "binary",
                    "description": "H*W little-endian float32 metres (or uint16 mm), row major; "
                    "the fields in headers: Deictic-Shape (H,W), Deictic-Dtype, "
                    "Deictic-Pixel-Size, Deictic-Origin-X, Deictic-Origin-Y, Deictic-Holding, "
                    "Deictic-Top-K, Deictic-State-Token, Deictic-Outcome (the JSON of an "
                    "OutcomeReport; docs/server.md)",
                }
            },
        },
    }
}
"""``openapi_extra`` of POST /v1/act."""
CHECKPOINT_BODY = {
    "requestBody": {
        "required": True,
        "content": {
            "application/octet-stream": {"schema": {"type": "string", "format": "binary"}},
            "multipart/form-data": {
                "schema": {
                    "type": "object",
                    "required": ["checkpoint"],
                    "properties": {"checkpoint": {"type": "string", "format": "binary"}},
                }
            },
        },
    }
}
"""``openapi_extra`` of PUT /v1/policy."""


def example_heightmap(
    shape: tuple[int, int], pixel_size: float, origin: tuple[float, float]
) -> NDArray[np.float32]:
    """An empty table with one 5 cm x 5 cm x 4 cm block at the workspace origin."""
    hm = np.zeros(shape, dtype=np.float32)
    r, c = (int(round(v)) for v in world_to_pixel(np.zeros(2), origin, pixel_size))
    half = max(1, int(round(0.025 / pixel_size)))
    r = min(max(r, 0), shape[0] - 1)
    c = min(max(c, 0), shape[1] - 1)
    hm[max(r - half, 0) : r + half, max(c - half, 0) : c + half] = 0.04
    return hm


def _add_model(schemas: dict[str, Any], model: type[BaseModel]) -> None:
    js = model.model_json_schema(ref_template="#/components/schemas/{model}")
    for name, sub in js.pop("$defs", {}).items():
        schemas.setdefault(name, sub)
    schemas[model.__name__] = js


def live_example(state: ServerState | None) -> tuple[str, Example] | None:
    """(the default policy's version, its example), or None before the state or it is there."""
    policy = state.store_of().current() if state is not None else None
    if state is None or policy is None:
        return None
    grid = policy.heightmap
    hm = example_heightmap(grid.shape, grid.pixel_size, grid.origin)
    req = act_request(hm, grid.pixel_size, grid.origin, holding=False, top_k=2)
    inp = ActInput(hm, req.pixel_size, req.origin, req.holding, None, req.top_k)
    resp = policy.answer(inp, state.codec)
    return policy.version, (req.model_dump(mode="json"), resp.model_dump(mode="json"))


def install_openapi(app: FastAPI) -> None:
    """Replace ``app.openapi`` with a builder that injects body schemas and the live example.

    The example is built for what ``app.state.server`` serves, once per version.
    """
    cache: dict[str, Any] = {}

    def build() -> dict[str, Any]:
        ex = live_example(getattr(app.state, "server", None))
        key = ex[0] if ex is not None else ""
        if cache.get("key") == key and "schema" in cache:
            schema: dict[str, Any] = cache["schema"]
            return schema
        schema = get_openapi(
            title=app.title, version=app.version, description=app.description, routes=app.routes
        )
        schemas = schema.setdefault("components", {}).setdefault("schemas", {})
        _add_model(schemas, ActRequest)
        _add_model(schemas, ActUpload)
        schemas["ActUpload"]["properties"]["heightmap"] = {
            "type": "string",
            "format": "binary",
            "description": ".npy (float32 metres) or 16-bit greyscale PNG (millimetres)",
        }
        if ex is not None:
            req, resp = ex[1]
            op = schema["paths"]["/v1/act"]["post"]
            op["requestBody"]["content"]["application/json"]["example"] = req
            ok = op["responses"]["200"]["content"]["application/json"]
            ok["example"] = resp
        cache.update(key=key, schema=schema)
        return schema

    app.openapi = build  # type: ignore[method-assign]
