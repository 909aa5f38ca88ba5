"""Schemathesis hooks of the API fuzz suite (loaded with ``SCHEMATHESIS_HOOKS``).

``scoped_key_sees_only_its_project``: with ``CONCORD_FUZZ_SCOPE_PROJECT`` set (the run of
a key scoped to that project), no successful response shows a row of another project.

``schema_valid_request_refused``: a request the OpenAPI document allows must never be
refused for its *shape*. The server answers such refusals with 400 or with a 422 whose
problem ``code`` is ``validation`` (a rule the schema states, or should). A 422 with
another code is a check the schema cannot state (a sequence of another project, a
pose that is not rigid, an archive that is corrupt), which a schema-valid request may
rightly get, so schemathesis' own ``positive_data_acceptance`` (any 422 fails) is off.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterator
from typing import Any

import schemathesis
from schemathesis import Case, CheckContext, Response
from schemathesis.generation import GenerationMode

SHAPE_CODES = frozenset({"validation"})
# Operations whose payload is an archive or a scan: a 415 there is about the bytes sent.
CONTENT_CHECKED = ("/sequences", "/frames", "/correct")


@schemathesis.check
def schema_valid_request_refused(ctx: CheckContext, response: Response, case: Case) -> bool | None:
    meta = case.meta
    if meta is None or meta.generation.mode != GenerationMode.POSITIVE:
        return None
    status = response.status_code
    if status == 400 or (status == 415 and not case.path.endswith(CONTENT_CHECKED)):
        raise AssertionError(f"schema-valid request refused with {status}: {response.text[:300]}")
    if status == 422:
        try:
            code = json.loads(response.text).get("code")
        except ValueError:
            code = None
        if code in SHAPE_CODES or code is None:
            raise AssertionError(
                f"schema-valid request refused as malformed (422 {code}): {response.text[:300]}"
            )
    return None


def _project_ids(value: Any, key: str | None = None) -> Iterator[int]:
    """Every ``project_id`` in a JSON body (and ``id`` of project objects)."""
    if isinstance(value, dict):
        if "class_map_name" in value and isinstance(value.get("id"), int):  # a project
            yield value["id"]
        for k, v in value.items():
            if k == "project_id" and isinstance(v, int):
                yield v
            else:
                yield from _project_ids(v, k)
    elif isinstance(value, list):
        for v in value:
            yield from _project_ids(v, key)


@schemathesis.check
def scoped_key_sees_only_its_project(
    ctx: CheckContext, response: Response, case: Case
) -> bool | None:
    scope = os.environ.get("CONCORD_FUZZ_SCOPE_PROJECT")
    if not scope or not 200 <= response.status_code < 300:
        return None
    if "json" not in (response.headers.get("content-type") or [""])[0]:
        return None
    try:
        body = json.loads(response.text)
    except ValueError:
        return None
    others = sorted({p for p in _project_ids(body) if p != int(scope)})
    if others:
        raise AssertionError(f"a key scoped to project {scope} saw projects {others}")
    return None
