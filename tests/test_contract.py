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
    assert set(r.headers["allow"].split(", ")) == {"GET", "HEAD", "POST", "DELETE", "OPTIONS"}, r.headers
    r = client.put("/api/stop")
    assert r.status_code == 405 and r.headers["allow"] == "POST, OPTIONS"
    assert "POST" in r.json()["message"]
    # HEAD is a GET without its body.
    got, head = client.get("/api/websocket.schema.json"), client.head("/api/websocket.schema.json")
    assert head.status_code == 200 and head.content == b"" and head.headers["content-length"] == \
        got.headers["content-length"]
    r = client.post("/docs")  # a route of FastAPI's own: its 405 keeps Allow, in the error body
    assert r.status_code == 405 and "GET" in r.headers["allow"] and r.json()["error"] == "method_not_allowed"
    r = client.get("/api/nothing-here")
    assert r.status_code == 404 and r.json()["error"] == "not_found" and "/api/nothing-here" in r.json()["message"]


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


def test_a_streamed_body_past_its_limit_is_413_and_a_server_fault_is_500_in_the_error_body(client):
    from digital_clay.server import protocol

    def chunks():  # no Content-Length: the guard counts the body as it arrives
        for _ in range(protocol.MAX_JSON_BYTES // 65536 + 2):
            yield b" " * 65536

    r = client.put("/api/shape", content=chunks(), headers={"content-type": "application/json"})
    assert r.status_code == 413 and r.json()["error"] == "too_large", r.text
    service = DeviceService.open("sim", seed=0)

    def broken():
        raise RuntimeError("the recorder's disk is gone")

    service.start_recording = broken
    with TestClient(create_app(service), raise_server_exceptions=False) as c:
        r = c.post("/api/recording/start")
        assert r.status_code == 500 and r.json() == {
            "error": "internal", "message": "the server failed on this request (the recorder's disk is gone); the "
                                            "device is unaffected and other requests are served"}
        assert c.get("/api/state").status_code == 200


def test_every_catalog_parameter_takes_its_documented_minimum_and_maximum(client):
    """The document's ranges are the server's: each mode's and material's parameter at both ends
    of its range is taken (the two ordered pairs at a value the other allows)."""
    doc = client.get("/api/openapi.json").json()["components"]["schemas"]
    for body, key, path in (("HapticBody", "mode", "/api/haptic"), ("MaterialBody", "material", "/api/material")):
        for branch in doc[body]["oneOf"]:
            name = branch["properties"][key]["const"]
            for param, spec in branch["properties"]["params"]["properties"].items():
                ends = [0, 1] if "anyOf" in spec else [spec["minimum"], spec["maximum"]]
                for value in ends:
                    params = {param: value}
                    if (name, param) == ("shaping", "still_speed"):
                        params["push_speed"] = max(value, 0.3)
                    elif (name, param) == ("shaping", "push_speed"):
                        params["still_speed"] = min(value, 0.005)
                    elif (name, param) == ("buckling", "residual_force"):
                        params["buckle_force"] = max(value, 0.3)
                    elif (name, param) == ("buckling", "buckle_force"):
                        params["residual_force"] = min(value, 0.15)
                    r = client.put(path, json={key: name, "params": params})
                    assert r.status_code == 200, (name, params, r.text)
    client.put("/api/haptic", json={"mode": "rigid"})


def test_the_page_and_the_api_page_work_with_a_token_and_load_nothing_from_the_web(tmp_path):
    from playwright.sync_api import sync_playwright

    from test_browser import CHROMIUM, CHROMIUM_ARGS, require_chromium, shoot

    require_chromium()
    with ServerProcess("--token", "s3cret") as served, sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, headless=True, args=CHROMIUM_ARGS)
        page = browser.new_page(viewport={"width": 1400, "height": 900})
        problems, fetched = [], []
        page.on("console", lambda m: problems.append(m.text) if m.type == "error" else None)
        page.on("request", lambda r: fetched.append(r.url))
        base = served.url.split("?")[0].rstrip("/")
        # The page itself, opened with its token, loads its files and shows the device.
        ui = browser.new_page()
        ui.on("pageerror", lambda e: problems.append(f"page error: {e}"))
        ui.goto(f"{base}/?token=s3cret")
        ui.wait_for_function("window.digitalClay && window.digitalClay.latest() !== null", timeout=30_000)
        ui.close()
        # Swagger UI leaves out its validator badge only on loopback names; it is off here anyway.
        page.goto(f"{base.replace('127.0.0.1', 'localhost')}/docs?token=s3cret")
        page.wait_for_function("document.querySelectorAll('.opblock').length >= 28", timeout=30_000)
        assert "Digital Clay" in page.inner_text(".info")
        page.click(".opblock-summary-path[data-path='/api/shape']")
        page.wait_for_selector(".opblock.is-open .responses-table")
        statuses = page.inner_text(".opblock.is-open .responses-table")
        assert all(code in statuses for code in ("200", "400", "409", "413", "500")), statuses
        shoot(page, "ui-api-docs.png")
        browser.close()
    assert not problems, problems
    assert all(url.startswith(base.replace("127.0.0.1", "localhost")) or url.startswith("data:") for url in fetched), \
        fetched


def test_the_api_page_is_served_from_the_package_without_a_cdn(client):
    if not (STATIC_DIR / "api-docs" / "swagger-ui-bundle.js").is_file():
        pytest.fail("the API page's files are not built: run `make web`")
    r = client.get("/docs")
    assert r.status_code == 200 and "/api-docs/swagger-ui-bundle.js" in r.text
    assert not re.search(r"(src|href)=[\"']https?://", r.text), "the API page loads something from the web"
    assert '"validatorUrl": null' in r.text, "Swagger UI would show swagger.io's validator badge"
    assert client.get("/api-docs/swagger-ui-bundle.js").status_code == 200
    for elsewhere in ("/api/docs", "/redoc"):
        assert client.get(elsewhere, follow_redirects=False).headers["location"] == "/docs"
