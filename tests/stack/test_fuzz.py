"""Schemathesis against both live services' OpenAPI schemas: no 5xx, every response matches its schema.

The servers run with the API token (sent by the fuzzer) and the tiny random model, so cases are cheap; the case
count per operation and the seed are fixed so CI is bounded and reproducible. A failure prints schemathesis's
report, with a curl command that reproduces the failing case.
"""

import os
import subprocess
import sys
from pathlib import Path

import httpx
import pytest

from tests.stack.conftest import TOKEN

ST = Path(sys.executable).parent / "st"
MAX_EXAMPLES = int(os.environ.get("INCLET_FUZZ_MAX_EXAMPLES", "40"))
CHECKS = "not_a_server_error,response_schema_conformance"


@pytest.mark.parametrize("service", ["encoder", "trainer"])
def test_schemathesis_finds_no_server_error(service: str, request: pytest.FixtureRequest, tmp_path: Path) -> None:
    url = request.getfixturevalue(f"{service}_url")
    # The schema is behind the token like the API it describes: read it here, hand schemathesis the file.
    schema = tmp_path / "openapi.json"
    schema.write_text(httpx.get(f"{url}/openapi.json", headers={"Authorization": f"Bearer {TOKEN}"}).text)
    command = [
        str(ST), "run", str(schema), "--url", url,
        "--header", f"Authorization: Bearer {TOKEN}",
        "--checks", CHECKS,
        "--max-examples", str(MAX_EXAMPLES),
        "--seed", "20240601",
        "--workers", "1",
        "--request-timeout", "120",
    ]  # fmt: skip
    # The stateful phase (POST /runs, then its run id in the other routes) is included: it is what reaches
    # the trainer's per-run routes with ids that exist. The runs it queues train in the trainer's worker and are
    # stopped with the server at the end of the session.
    result = subprocess.run(command, cwd=tmp_path, capture_output=True, text=True, timeout=600)
    report = result.stdout[-12000:] + result.stderr[-3000:]
    assert result.returncode == 0, report
    assert "Test cases:" in result.stdout and " passed" in result.stdout, report
