"""Property-based tests of the API against its own OpenAPI spec (schemathesis), bounded in time.

Every operation is called with generated parameters and bodies, as an admin (as a dispatcher for
uploads); the server must never answer 5xx and its answers must match the documented schemas.
(Driven with hypothesis directly: schemathesis' pytest plugin does not load under this pytest.)
"""

from __future__ import annotations

import time
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis.errors import Unsatisfiable

schemathesis = pytest.importorskip("schemathesis", reason="schemathesis is not installed (test extra)")

MAX_EXAMPLES = 10
pytestmark = pytest.mark.slow
BUDGET_S = 50.0


def test_api_conforms_to_its_spec(tmp_path: Path) -> None:
    from kg_server_helpers import make_world  # type: ignore[import-not-found]
    from schemathesis import GenerationMode
    from schemathesis.checks import not_a_server_error
    from schemathesis.specs.openapi.checks import response_schema_conformance

    world = make_world(tmp_path)
    schema = schemathesis.openapi.from_asgi("/openapi.json", world.client.app)
    ops = [r.ok() for r in schema.get_all_operations()]
    assert len(ops) >= 15
    t0 = time.monotonic()
    calls: dict[str, int] = {}

    def property_test(op, mode):  # type: ignore[no-untyped-def]
        # Uploads as a dispatcher; logout revokes its token, so it gets one nobody else uses here.
        who = {("POST", "/api/v1/visits"): "dispA", ("POST", "/api/v1/auth/logout"): "docB2"}.get(
            (op.method.upper(), op.path), "admin")

        @given(case=op.as_strategy(generation_mode=mode))
        @settings(max_examples=MAX_EXAMPLES, deadline=None, database=None,
                  suppress_health_check=list(HealthCheck))
        def check(case) -> None:  # type: ignore[no-untyped-def]
            headers = {**(case.headers or {}), **world.h(who)}
            case.call_and_validate(headers=headers, checks=[not_a_server_error, response_schema_conformance])
            calls[f"{mode.value} {op.label}"] = calls.get(f"{mode.value} {op.label}", 0) + 1

        return check

    for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):
        for op in ops:
            if time.monotonic() - t0 > BUDGET_S:
                pytest.fail(f"property tests exceeded their {BUDGET_S} s budget at {op.label}")
            try:
                property_test(op, mode)()
            except Unsatisfiable:
                # Some operations have no invalid input (no body, only free-form optional headers).
                assert mode is GenerationMode.NEGATIVE, op.label
    positive = [k for k in calls if k.startswith("positive")]
    assert len(positive) == len(ops) and sum(calls.values()) >= len(ops) * 4
