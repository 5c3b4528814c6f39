"""The HTTP API keeps its OpenAPI document: schemathesis with every check against a served twin
(a fixed seed, bounded examples), and the contract's parts one by one — one error body for
every refusal, OPTIONS and Allow, the document's device-specific limits, the API page served
from the package.

The run's figures (operations, cases, failures) are written to
out/test-artifacts/contract.json.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from digital_clay.server import STATIC_DIR
from digital_clay.server.app import create_app
from digital_clay.server.process import ServerProcess
from digital_clay.server.service import DeviceService

HERE = Path(__file__).resolve().parent
ARTIFACTS = HERE.parent / "out" / "test-artifacts"
SCHEMATHESIS = Path(sys.executable).with_name("st")
EXAMPLES, SEED = 40, 1


@pytest.fixture(scope="module")
def client():
    service = DeviceService.open("sim", seed=0)
    service.start()
    try:
        with TestClient(create_app(service)) as c:
            yield c
    finally:
        service.stop()


def test_schemathesis_with_every_check_finds_no_failure_against_the_served_twin(tmp_path):
    report = tmp_path / "junit.xml"
    with ServerProcess() as served:
        done = subprocess.run(
            [str(SCHEMATHESIS), "--config-file", str(HERE / "contract" / "schemathesis.toml"), "run",
             f"{served.url.rstrip('/')}/api/openapi.json", "--checks", "all", "--max-examples", str(EXAMPLES),
             "--seed", str(SEED), "--workers", "1", "--no-color", "--generation-database", "none",
             "--rate-limit", "80/s", "--report", "junit", "--report-junit-path", str(report)],
            capture_output=True, text=True, timeout=600, cwd=tmp_path)
    out = done.stdout
    tested = re.search(r"Tested: (\d+)", out)
    cases = re.search(r"(\d+) generated", out)
    failures = re.search(r"(\d+) unique failures?", out)
    figures = {"operations": int(tested.group(1)) if tested else None,
               "cases": int(cases.group(1)) if cases else None,
               "failures": int(failures.group(1)) if failures else 0,
               "seed": SEED, "max_examples": EXAMPLES, "exit_code": done.returncode}
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    (ARTIFACTS / "contract.json").write_text(json.dumps(figures, indent=1))
    summary = "\n".join(line[:300] for line in out.splitlines()[-80:])
    assert done.returncode == 0, f"schemathesis failed ({figures}):\n{summary}\n{done.stderr[-2000:]}"
    assert figures["operations"] is not None and figures["operations"] >= 28, summary
    assert figures["cases"] is not None and figures["cases"] > 1000, summary


def test_every_refusal_has_the_one_error_body(client):
    cases = [
        ("put", "/api/shape", {"json": {"heights_mm": "flat"}}, 400),          # a type error (was FastAPI's 422)
        ("put", "/api/shape", {"json": {"heights_mm": [1.0] * 3}}, 400),       # a size error
        ("put", "/api/shape", {"content": b"\xff{", "headers": {"content-type": "application/json"}}, 400),
        ("put", "/api/shape/pin", {"json": {"x": True, "y": 0, "height_mm": 5}}, 400),
        ("get", "/api/telemetry?x=99", {}, 400),
        ("get", "/api/recording.parquet", {}, 404),
        ("post", "/api/recording/stop", {}, 409),
        ("patch", "/api/shape", {}, 405),
        ("put", "/api/shape", {"content": b"x", "headers": {"content-type": "text/plain"}}, 415),
    ]
    for method, path, kw, status in cases:
        r = getattr(client, method)(path, **kw)
        assert r.status_code == status, (method, path, r.status_code, r.text)
        body = r.json()
        assert set(body) == {"error", "message"} and body["message"], (path, body)


def test_options_and_unknown_methods_name_the_methods_a_path_takes(client):
    r = client.options("/api/animation")
    assert r.status_code == 204, r.status_code
    assert set(r.headers["allow"].split(", ")) == {"GET", "POST", "DELETE", "OPTIONS"}, r.headers
    r = client.put("/api/stop")
    assert r.status_code == 405 and r.headers["allow"] == "POST, OPTIONS"
    assert "POST" in r.json()["message"]


def test_the_document_states_this_devices_sizes_ranges_and_every_status(client):
    doc = client.get("/api/openapi.json").json()
    schemas = doc["components"]["schemas"]
    heights = schemas["ShapeBody"]["properties"]["heights_mm"]
    assert heights["minItems"] == heights["maxItems"] == 25
    assert schemas["PinHeightBody"]["properties"]["x"]["maximum"] == 4
    assert [b["properties"]["mode"]["const"] for b in schemas["HapticBody"]["oneOf"]] == \
        ["rigid", "admittance", "impedance", "shaping"]
    stiffness = next(b for b in schemas["HapticBody"]["oneOf"] if b["properties"]["mode"]["const"] == "impedance")
    assert stiffness["properties"]["params"]["properties"]["stiffness"]["maximum"] == 3000.0
    assert "HTTPValidationError" not in schemas and "ErrorBody" in schemas
    for path, operations in doc["paths"].items():
        for method, operation in operations.items():
            codes = set(operation["responses"])
            assert "422" not in codes, (method, path)
            assert {"401", "403"} <= codes, (method, path)
            if method != "get":
                assert {"413", "415", "429"} <= codes, (method, path)
            if operation.get("parameters") or operation.get("requestBody"):
                assert "400" in codes, (method, path)
    with TestClient(create_app(DeviceService.open("sim", rows=2, cols=3, seed=0))) as other:
        small = other.get("/api/openapi.json").json()["components"]["schemas"]
    assert small["ShapeBody"]["properties"]["heights_mm"]["maxItems"] == 6


def test_the_api_page_is_served_from_the_package_without_a_cdn(client):
    if not (STATIC_DIR / "api-docs" / "swagger-ui-bundle.js").is_file():
        pytest.fail("the API page's files are not built: run `make web`")
    r = client.get("/docs")
    assert r.status_code == 200 and "/api-docs/swagger-ui-bundle.js" in r.text
    assert not re.search(r"(src|href)=[\"']https?://", r.text), "the API page loads something from the web"
    assert client.get("/api-docs/swagger-ui-bundle.js").status_code == 200
    for elsewhere in ("/api/docs", "/redoc"):
        assert client.get(elsewhere, follow_redirects=False).headers["location"] == "/docs"
