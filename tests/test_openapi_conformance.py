"""The served OpenAPI document declares every status its routes answer. Schemathesis reads a real dmil-server's live
`/openapi.json` and sends it requests generated from the document (path parameters, JSON and multipart bodies, valid
and invalid; with the bearer token, so that state-changing routes are reached, and without it); every answer must be
a status its operation declares, with the body and content type declared for it ({error, detail} for errors), and
never a 5xx. Bounded: a fixed number of examples per run, a timeout per request, no shrinking, a time budget for the
whole; loopback only."""

from __future__ import annotations

import json
import time

import pytest
import schemathesis
from hypothesis import HealthCheck, Phase, given, settings
from hypothesis import strategies as st
from schemathesis import GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.errors import FailureGroup
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    response_schema_conformance,
    status_code_conformance,
)
from server_harness import TOKEN, ServerProcess, http

from dmil_deploy.algo.config import make_config
from dmil_deploy.deploy.bundle import initialised_bundle
from dmil_deploy.embodiments import generic

pytestmark = pytest.mark.server

AUTH = {"Authorization": f"Bearer {TOKEN}"}
CHECKS = [status_code_conformance, not_a_server_error, response_schema_conformance, content_type_conformance]
EXAMPLES = 25  # per operation and generation mode
UNAUTHENTICATED_EXAMPLES = 5  # per state-changing operation, without the token: 401 must be declared
BUDGET_S = 50.0  # the whole fuzzing run; past it the remaining operations are not started (and the test fails)
KNOWN = "arm-1"  # a registered robot, so that robot routes are reached past their 404


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    root = tmp_path_factory.mktemp("conformance")
    cfg = make_config("synthetic", hidden=16, depth=2, adapt={"steps": 5, "lr": 0.05})
    bundle = initialised_bundle(root / "tiny", cfg, generic(3, 2), obs_bound=1.0)
    srv = ServerProcess([str(bundle)], root / "s", extra=["--max-body-mb", "1", "--body-timeout-s", "2"]).wait_ready()
    srv.client.register(KNOWN)
    yield srv
    srv.stop()


def cases(operation, mode: GenerationMode):
    """Generated cases; for a robot route, half of them about the registered robot."""
    generated = operation.as_strategy(mode)
    if "robot_id" not in operation.path:
        return generated
    return st.one_of(generated, operation.as_strategy(mode, path_parameters={"robot_id": KNOWN}))


def runs(operation) -> list[tuple[GenerationMode, dict[str, str], int]]:
    """(mode, headers, examples) to fuzz an operation with. Invalid data needs something to break: a body (a path
    parameter is text, and any text is one)."""
    plans = [(GenerationMode.POSITIVE, AUTH, EXAMPLES)]
    if len(operation.body):
        plans.append((GenerationMode.NEGATIVE, AUTH, EXAMPLES))
    if operation.method.upper() != "GET":
        plans.append((GenerationMode.POSITIVE, {}, UNAUTHENTICATED_EXAMPLES))
    return plans


def fuzz(operation, mode: GenerationMode, headers: dict[str, str], examples: int, base_url: str) -> str | None:
    """Run the checks on `examples` generated requests; the first failure, or None."""

    @settings(
        max_examples=examples, deadline=None, database=None, derandomize=True, phases=[Phase.explicit, Phase.generate],
        suppress_health_check=list(HealthCheck), report_multiple_bugs=False,
    )  # fmt: skip
    @given(cases(operation, mode))
    def check(case) -> None:
        case.call_and_validate(base_url=base_url, headers=headers, checks=CHECKS, timeout=10)

    try:
        check()
    except (AssertionError, FailureGroup) as err:  # a failed check, or several (a BaseExceptionGroup)
        token = "with" if headers else "without"
        return f"{operation.label} ({mode}, {token} the token): {type(err).__name__}: {err}"[:2000]
    return None


def test_every_answer_is_a_declared_status_and_never_a_server_error(server) -> None:
    schema = schemathesis.openapi.from_url(f"{server.url}/openapi.json", timeout=10)
    operations = [result.ok() for result in schema.get_all_operations()]
    assert len(operations) >= 14, [op.label for op in operations]
    deadline, failures = time.monotonic() + BUDGET_S, []
    for operation in operations:
        for mode, headers, examples in runs(operation):
            assert time.monotonic() < deadline, f"fuzzing ran past {BUDGET_S} s at {operation.label}"
            server.client.register(KNOWN)  # again: a DELETE generated earlier may have removed it
            failure = fuzz(operation, mode, headers, examples, server.url)
            if failure:
                failures.append(failure)
    assert not failures, "\n\n".join(failures)


def test_the_fuzzer_flags_a_status_the_document_leaves_out(server) -> None:
    """The check has teeth: with 404 struck from GET /robots/{robot_id}, asking about an unknown robot fails it."""
    doc = json.loads(http(server, "/openapi.json")[1])
    del doc["paths"]["/robots/{robot_id}"]["get"]["responses"]["404"]
    schema = schemathesis.openapi.from_dict(doc)
    operation = schema["/robots/{robot_id}"]["GET"]
    case = operation.Case(path_parameters={"robot_id": "nobody-here"})
    with pytest.raises((AssertionError, FailureGroup), match="Undocumented status code"):
        case.call_and_validate(base_url=server.url, headers=AUTH, checks=CHECKS, timeout=10)
