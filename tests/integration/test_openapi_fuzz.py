"""Property-based run of the API against its own OpenAPI document (schemathesis).

Every operation of ``/openapi.json`` gets generated requests, valid and invalid (a bounded
number per operation: the whole run stays under a minute), with a team's API key, on the
real app (SQLite here; the routes are the same on PostgreSQL). Checked on every response:

- no 5xx (``not_a_server_error``);
- the status code is one the document lists for the operation (``status_code_conformance``);
- the media type and the body match the documented schema (``content_type_conformance``,
  ``response_schema_conformance``; errors are problem details) and documented headers too.

Work the API would send (study steps, fits) is recorded, not run. Not checked: that every
schema-valid request is accepted (``positive_data_acceptance``): a study ``spec`` or a fit
is a free-form object in the document (validated by the study layer), so most generated ones
are rightly refused with a 422.
"""
from __future__ import annotations

import pytest
import schemathesis
from hypothesis import HealthCheck, settings
from schemathesis.specs.openapi import checks as oa

from service.orchestration.dispatch import RecordingDispatcher

from .test_models_api import upload_csv

CHECKS = [schemathesis.checks.not_a_server_error, oa.status_code_conformance, oa.content_type_conformance,
          oa.response_schema_conformance, oa.response_headers_conformance]
EXAMPLES = 12


@pytest.fixture
def fuzz_app(client, make_team, backend):
    if backend != "sqlite":
        pytest.skip("the fuzz run uses SQLite only (the routes are the same on PostgreSQL; keeps the suite short)")
    team = make_team("fuzz")
    upload_csv(client, team)  # one dataset, so that some ids exist
    client.app.state.dispatcher = RecordingDispatcher()
    client.app.state.fuzz_headers = team.headers
    return client.app


@pytest.fixture
def api_schema(fuzz_app):
    return schemathesis.openapi.from_asgi("/openapi.json", fuzz_app)


schema = schemathesis.pytest.from_fixture("api_schema")


@schema.parametrize()
@settings(max_examples=EXAMPLES, deadline=None, derandomize=True,
          suppress_health_check=list(HealthCheck))
def test_the_api_conforms_to_its_openapi_document(case, fuzz_app):
    case.call_and_validate(headers=dict(fuzz_app.state.fuzz_headers), checks=CHECKS)
