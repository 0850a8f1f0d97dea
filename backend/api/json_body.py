"""A JSON request body validated straight from its bytes, for the hot routes.

FastAPI decodes a body with json.loads and then validates the Python objects; pydantic's own
parser does both in one pass, which saved about 0.3 ms per 100-label submission
(`benchmarks/api.py`). Such a route reads `Request` itself, so its body is documented with
`openapi_extra=request_body(Model)`.
"""

from __future__ import annotations

from typing import Any, TypeVar

from fastapi import Request
from fastapi.exceptions import RequestValidationError
from pydantic import BaseModel, ValidationError

M = TypeVar("M", bound=BaseModel)


def _inlined(node: Any, defs: dict[str, Any]) -> Any:
    if isinstance(node, dict):
        if "$ref" in node:
            return _inlined(defs[node["$ref"].rsplit("/", 1)[1]], defs)
        return {key: _inlined(value, defs) for key, value in node.items()}
    if isinstance(node, list):
        return [_inlined(value, defs) for value in node]
    return node


def request_body(model: type[BaseModel]) -> dict[str, Any]:
    """openapi_extra documenting `model` as the route's required JSON body (its schema
    inlined: a route's own $defs have no place in the document's components)."""
    schema = model.model_json_schema()
    schema = _inlined(schema, schema.pop("$defs", {}))
    return {"requestBody": {"required": True, "content": {"application/json": {"schema": schema}}}}


async def json_body(request: Request, model: type[M]) -> M:
    """The body as `model`; 422 as FastAPI words it (loc starting with "body") otherwise."""
    try:
        return model.model_validate_json(await request.body())
    except ValidationError as exc:
        errors = [{**error, "loc": ("body", *error["loc"])} for error in exc.errors()]
        raise RequestValidationError(errors) from None
