"""The HTTP and WebSocket API over a :class:`DeviceService`, and the browser UI's files.

Rules that hold for every request (:class:`Guard`):

* with a token, every request needs it: ``Authorization: Bearer TOKEN`` or ``?token=TOKEN``
  (a browser cannot set headers on a WebSocket or a download link). A page opened with
  ``?token=`` gets it as a same-site, HTTP-only cookie too, which its own files (the script and
  stylesheet it loads, outside ``/api``) are then taken with; the API never takes the cookie
  (no request from elsewhere can carry the token by itself);
* on a loopback address, the ``Host`` header must name this server (127.0.0.1, localhost or
  ::1 with its port), so that a web page whose name was re-pointed at 127.0.0.1 (DNS
  rebinding) cannot pass as the server's own origin;
* a WebSocket, and any request that changes something, must come from the page's own origin
  (or one allowed with ``--allow-origin``) when it carries an ``Origin`` header — a page on
  another site cannot drive the device through the visitor's browser;
* bodies that change something must say what they are (``application/json``, or
  ``application/octet-stream`` / an image or STL type for uploads), which also keeps other
  sites' plain form posts out;
* bodies and messages are limited in size, and each client in rate.

A refused request gets a JSON error naming the problem; a refused WebSocket message gets an
``error`` frame and the connection stays open. The WebSocket's telemetry is binary (header,
16-bit pin arrays, JSON trailer: ``protocol.encode_telemetry``, ``docs/websocket.md``); every
other message is JSON text.
"""

from __future__ import annotations

import asyncio
import collections
import json
import logging
import math
import os
import secrets
import time
from pathlib import Path
from urllib.parse import parse_qs, quote

import numpy as np
from fastapi import FastAPI, HTTPException, Query, Request, WebSocket, WebSocketDisconnect
from fastapi.concurrency import run_in_threadpool
from fastapi.exceptions import RequestValidationError
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.openapi.utils import get_openapi
from fastapi.responses import HTMLResponse, JSONResponse, RedirectResponse, Response, StreamingResponse
from fastapi.staticfiles import StaticFiles
from pydantic import BaseModel, Field, ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException

from . import protocol as p
from .contract import errors, openapi_document
from .service import DeviceService, RequestError, upload_name

STATIC_DIR = Path(__file__).with_name("static")
log = logging.getLogger("digital_clay.server")
#: Clients whose request rate is tracked at once.
MAX_CLIENTS_TRACKED = 1024
UPLOAD_TYPES = ("application/octet-stream", "image/", "model/stl", "application/sla", "application/vnd.ms-pki.stl")
#: How long a request to clear a device fault waits for the device to report it cleared, s.
CLEAR_WAIT_S = 0.5
REPLAY_TYPES = ("application/octet-stream", "application/vnd.apache.parquet", "application/x-parquet")
#: The spellings of true and false a mesh upload's ``fit`` takes (besides ``auto``).
FIT_TRUE = ("true", "True", "1", "yes", "on")
FIT_FALSE = ("false", "False", "0", "no", "off")


class TokenBucket:
    """``rate`` events per second on average, ``burst`` at once."""

    def __init__(self, rate: float, burst: float):
        self.rate, self.burst = rate, burst
        self.level, self.when = burst, time.monotonic()

    def take(self) -> bool:
        """Spend one token; False if there is none."""
        now = time.monotonic()
        self.level = min(self.burst, self.level + (now - self.when) * self.rate)
        self.when = now
        if self.level < 1.0:
            return False
        self.level -= 1.0
        return True

    def wait_s(self) -> float:
        """Seconds until the next token (0 if one is there)."""
        return max(0.0, (1.0 - self.level) / self.rate)


#: The cookie that carries the token to the page's own files.
TOKEN_COOKIE = "dclay_token"


def _query_token(scope) -> str | None:
    """The ``token`` of the request's query, if any."""
    return parse_qs(scope.get("query_string", b"").decode()).get("token", [None])[0]


def _header(scope, name: bytes) -> str | None:
    for key, value in scope.get("headers", []):
        if key == name:
            return value.decode("latin-1")
    return None


class Guard:
    """ASGI middleware enforcing the token, the origin, content types, body size and the
    per-client request rate of changing requests."""

    def __init__(self, app, token: str | None, allowed_origins: tuple[str, ...] = (),
                 allowed_hosts: tuple[str, ...] | None = None, methods: dict[str, tuple[str, ...]] | None = None):
        self.app = app
        #: The methods each API path takes (``Allow``); another method is answered 405, OPTIONS 204.
        self.methods = methods or {}
        self.token = token
        self.allowed_origins = set(allowed_origins)
        self.allowed_hosts = None if allowed_hosts is None else {h.lower() for h in allowed_hosts}
        self.buckets: dict[str, TokenBucket] = {}

    def origin_allowed(self, scope) -> bool:
        """No Origin (not a browser), the request's own host, or an allowed origin."""
        origin = _header(scope, b"origin")
        if origin is None:
            return True
        host = _header(scope, b"host")
        return origin in self.allowed_origins or (host is not None and origin in (f"http://{host}", f"https://{host}"))

    def authorised(self, scope) -> bool:
        """No token asked, or the request carries it (bearer header, else ``?token=``)."""
        if self.token is None:
            return True
        auth = _header(scope, b"authorization")
        given = auth[len("Bearer "):] if auth and auth.startswith("Bearer ") else _query_token(scope)
        return self._matches(given)

    def _matches(self, given: str | None) -> bool:
        return self.token is not None and given is not None and \
            secrets.compare_digest(given.encode(), self.token.encode())

    def _cookie_token(self, scope) -> bool:
        """The request carries the token's cookie (set when the page was opened with it)."""
        for part in (_header(scope, b"cookie") or "").split(";"):
            name, _, value = part.strip().partition("=")
            if name == TOKEN_COOKIE and self._matches(value):
                return True
        return False

    def _setting_cookie(self, send):
        """``send`` with the token's cookie added to the response's headers."""
        cookie = f"{TOKEN_COOKIE}={self.token}; Path=/; HttpOnly; SameSite=Strict".encode("latin-1")

        async def wrapped(message):
            if message["type"] == "http.response.start":
                message = {**message, "headers": [*message.get("headers", []), (b"set-cookie", cookie)]}
            await send(message)

        return wrapped

    async def __call__(self, scope, receive, send):
        if scope["type"] not in ("http", "websocket"):
            return await self.app(scope, receive, send)
        host = (_header(scope, b"host") or "").lower()
        if self.allowed_hosts is not None and host not in self.allowed_hosts:
            return await self._refuse(scope, receive, send, 403, "forbidden_host",
                                      f"Host {host!r} is not this server; use one of {sorted(self.allowed_hosts)}")
        page_file = scope["type"] == "http" and not scope["path"].startswith("/api")
        if self.token is not None and page_file and not self.authorised(scope) and self._cookie_token(scope):
            pass  # one of the page's own files, fetched by the page that the token opened
        elif not self.authorised(scope):
            return await self._refuse(scope, receive, send, 401, "unauthorised",
                                      "this server needs its token: Authorization: Bearer TOKEN or ?token=TOKEN")
        if scope["type"] == "websocket":
            if not self.origin_allowed(scope):
                return await self._refuse(scope, receive, send, 403, "forbidden_origin",
                                          f"WebSocket from origin {_header(scope, b'origin')!r} refused")
            return await self.app(scope, receive, send)
        method = scope["method"]
        allowed = self.methods.get(scope["path"])
        if self.token is not None and page_file and _query_token(scope) is not None:
            send = self._setting_cookie(send)
        if allowed is not None and method == "HEAD" and "GET" in allowed:
            # HEAD is a GET without its body (the routes are GET only).
            return await self.app({**scope, "method": "GET"}, receive, _without_body(send))
        if allowed is not None and method not in allowed:
            allow = ", ".join((*allowed, *(("HEAD",) if "GET" in allowed else ()), "OPTIONS"))
            if method == "OPTIONS":
                return await Response(status_code=204, headers={"Allow": allow})(scope, receive, send)
            response = JSONResponse({"error": "method_not_allowed", "message": f"{method} is not taken at "
                                     f"{scope['path']}; it takes {allow}"}, status_code=405, headers={"Allow": allow})
            return await response(scope, receive, send)
        if method not in ("GET", "HEAD", "OPTIONS"):
            if not self.origin_allowed(scope):
                return await self._refuse(scope, receive, send, 403, "forbidden_origin",
                                          f"requests from origin {_header(scope, b'origin')!r} are refused")
            client = (scope.get("client") or ("?", 0))[0]
            if client not in self.buckets and len(self.buckets) >= MAX_CLIENTS_TRACKED:
                self.buckets.clear()  # forget idle clients rather than grow without bound
            bucket = self.buckets.setdefault(client, TokenBucket(p.RATE_PER_S, p.RATE_BURST))
            if not bucket.take():
                # Retry-After takes whole seconds: the next token comes sooner, so at least 1.
                retry = {"Retry-After": str(max(1, math.ceil(bucket.wait_s())))}
                return await self._refuse(scope, receive, send, 429, "rate_limited",
                                          f"more than {p.RATE_PER_S:g} requests/s; slow down", retry)
            replay = scope["path"] == "/api/replay"
            upload = replay or scope["path"] in ("/api/shape/image", "/api/shape/stl")
            limit = p.MAX_REPLAY_BYTES if replay else p.MAX_UPLOAD_BYTES if upload else p.MAX_JSON_BYTES
            length = _header(scope, b"content-length")
            if length is not None and length.isdigit() and int(length) > limit:
                return await self._refuse(scope, receive, send, 413, "too_large",
                                          f"the body is {length} bytes; at most {limit} are taken here")
            kind = (_header(scope, b"content-type") or "").split(";")[0].strip().lower()
            has_body = length not in (None, "0") or _header(scope, b"transfer-encoding") is not None
            if has_body:
                allowed = REPLAY_TYPES if replay else UPLOAD_TYPES if upload else ("application/json",)
                if not any(kind == a or (a.endswith("/") and kind.startswith(a)) for a in allowed):
                    message = (_not_a_file(scope) if upload else None) or \
                        f"content type {kind or 'none'!r} is not taken here; send {' or '.join(allowed)}"
                    return await self._refuse(scope, receive, send, 415, "unsupported_media_type", message)
            receive = self._limited(receive, limit)
        return await self.app(scope, receive, send)

    @staticmethod
    def _limited(receive, limit: int):
        """Count a streamed body and stop it past ``limit``."""
        seen = 0

        async def wrapped():
            nonlocal seen
            message = await receive()
            if message["type"] == "http.request":
                seen += len(message.get("body", b""))
                if seen > limit:
                    raise _BodyTooLarge(limit)
            return message

        return wrapped

    async def _refuse(self, scope, receive, send, status: int, error: p.ErrorKind, message: str,
                      headers: dict[str, str] | None = None):
        if scope["type"] == "websocket":
            await receive()  # the connect message
            await send({"type": "websocket.close", "code": 1008, "reason": message[:120]})
            return
        response = JSONResponse(p.ErrorBody(error=error, message=message).model_dump(), status_code=status,
                                headers=headers)
        await response(scope, receive, send)


def _without_body(send):
    """``send`` with the response's body left out (the headers, its length included, stay)."""

    async def wrapped(message):
        if message["type"] == "http.response.body":
            message = {**message, "body": b""}
        await send(message)

    return wrapped


#: What each upload takes, as a person choosing a file reads it.
UPLOAD_KINDS = {
    "/api/shape/image": ("image", "is not an image: choose a PNG, JPEG, GIF, BMP, TIFF or WebP file"),
    "/api/shape/stl": ("stl", "is not an STL file: choose a mesh saved as STL (.stl)"),
    "/api/replay": ("recording", "is not a recording: choose a Parquet file saved by Start/Stop recording"),
}


def _not_a_file(scope) -> str | None:
    """An upload of a type its endpoint does not take, said of the file (by the name the page
    gave it) rather than of its content type."""
    kind = UPLOAD_KINDS.get(scope.get("path", ""))
    if kind is None:
        return None
    name = parse_qs(scope.get("query_string", b"").decode(errors="replace")).get("name", [None])[0]
    return f"{upload_name(name, kind[0])} {kind[1]}"


class _BodyTooLarge(HTTPException):
    """A streamed body past its limit. An HTTPException, so that FastAPI's body parser lets it
    through as it is (any other exception there becomes its 400 "error parsing the body")."""

    def __init__(self, limit: int):
        super().__init__(413, f"the body is larger than {limit} bytes, the most taken here")
        self.limit = limit


class Ack(BaseModel):
    """What a command did."""

    ok: bool = True
    result: dict = {}


class StateResponse(BaseModel):
    """The device and what it is doing."""

    device: p.DeviceInfo
    modes: list[p.Choice] = Field(..., description="The surface's modes")
    haptic_modes: list[p.HapticChoice] = Field(..., description="The haptic modes, with their parameters (SI)")
    materials: list[p.HapticChoice] = Field(..., description="The materials, with their parameters (SI)")
    mode: str = Field(..., description="The surface's mode: display or off")
    haptic: p.HapticState = Field(..., description="The haptic mode in force and the surface's materials")
    material: str = Field(..., description="The material last given")
    shape_mm: list[float]
    supply: p.SupplyState
    loop: p.LoopHealth
    link: p.LinkHealth | None = Field(None, description="The serial link and the device's status flags; null for "
                                                        "the twin")
    disabled_pins: list[p.DisabledPin] = Field(default_factory=list, description="Pins out of service (a failed "
                                                                                 "check), with why")
    drifted_pins: list[p.DriftedPin] = Field(default_factory=list, description="Pins whose model left its "
                                                                               "calibrated band in use")


def _validation_message(error: ValidationError | RequestValidationError) -> str:
    """What is wrong with a request or a message, in words: the field and what it must be."""
    parts = []
    for e in error.errors()[:5]:
        ctx = e.get("ctx") or {}
        if e["type"] == "json_invalid":
            at = e["loc"][-1] if e["loc"] and isinstance(e["loc"][-1], int) else None
            parts.append(f"the body is not valid JSON ({ctx.get('error', 'unreadable')}"
                         + (f" at character {at})" if at is not None else ")"))
            continue
        if e["type"] == "union_tag_invalid":
            parts.append(f"type {ctx.get('tag')!r} is not a message this server takes; the types are "
                         f"{ctx.get('expected_tags')}")
            continue
        if e["type"] == "union_tag_not_found":
            parts.append(f"the message has no {ctx.get('discriminator', 'type')} field: say which message it is")
            continue
        where = ".".join(str(x) for x in e["loc"]) or "message"
        parts.append(f"{where}: {e['msg']}")
    return "; ".join(parts)


def _teleop_state(state: dict) -> dict:
    """A :meth:`TeleopLink.state` in the API's units (mm at the edge)."""
    caps = state.get("capabilities") or {}
    scene = state.get("scene")
    out = {k: state[k] for k in ("remote", "connected", "message", "lost_for_s", "losses")}
    out["scene_name"] = caps.get("scene")
    out["carriage_range_mm"] = ([[v * 1e3 for v in r] for r in caps["carriage_range_m"]]
                                if "carriage_range_m" in caps else None)
    if scene is not None:
        out["scene"] = {"time_s": scene["time_s"], "carriage_mm": [v * 1e3 for v in scene["carriage_m"]],
                        "poses": {g: [v * 1e3 for v in pose[:3]] + list(pose[3:]) for g, pose in scene["poses"].items()},
                        "heights_mm": [v * 1e3 for v in scene["heights_m"]], "forces_n": scene["forces_n"],
                        "touched": scene["touched"]}
    models = state.get("rendered_n_per_m")
    out["rendered_n_per_m"] = [k for row in models for k in row] if models is not None else None
    status = state.get("remote_status") or {}
    out["real_time_factor"] = status.get("real_time_factor")
    return out


def create_app(service: DeviceService, token: str | None = None, allowed_origins: tuple[str, ...] = (),
               allowed_hosts: tuple[str, ...] | None = None, static_dir: Path = STATIC_DIR) -> Guard:
    """The ASGI application: the API under ``/api``, the UI at ``/``. ``allowed_hosts`` (``None``:
    any) lists the ``Host`` values taken."""
    app = FastAPI(title="Digital Clay", version=str(p.PROTOCOL_VERSION),
                  description="Drive a Digital Clay pin array: shapes, modes, the simulated finger, "
                              "recordings. Live telemetry and commands: WebSocket /api/ws "
                              "(schema: /api/websocket.schema.json). This document is this device's: its "
                              "sizes and ranges are the ones the server enforces. Every refusal (4xx) and failure "
                              "(5xx) carries the error body {error, message}.",
                  docs_url=None, redoc_url=None, openapi_url=None)

    def refused(error: p.ErrorKind, message: str, status: int) -> JSONResponse:
        return JSONResponse(p.ErrorBody(error=error, message=message).model_dump(), status_code=status)

    @app.exception_handler(RequestError)
    async def request_error(_request, exc: RequestError):
        return refused(exc.kind, str(exc), exc.status)

    @app.exception_handler(RequestValidationError)
    async def invalid_request(request: Request, exc: RequestValidationError):
        # Every malformed request is a 400 with the error body; the supply's and the haptic
        # level's say what their bodies take.
        usage = _supply_usage(service) if request.url.path == "/api/supply" else _haptic_usage(request.url.path)
        message = _validation_message(exc)
        return refused("invalid", f"{message}; {usage}" if usage else message, 400)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException):
        # FastAPI's and Starlette's own refusals (a body that is not JSON at all, an unknown
        # path, a method a static file does not take) in the error body, their headers kept.
        path, method = request.url.path, request.method
        kinds: dict[int, tuple[p.ErrorKind, str]] = {
            400: ("malformed", "the body is not JSON that can be read: send a JSON object"),
            404: ("not_found", f"there is nothing at {path}: the API is under /api (GET /api/openapi.json lists "
                               "it, /docs shows it)"),
            405: ("method_not_allowed", f"{method} is not taken at {path}"),
            413: ("too_large", str(exc.detail)),
        }
        error, message = kinds.get(exc.status_code, ("invalid", str(exc.detail)))
        response = refused(error, message, exc.status_code)
        response.headers.update(exc.headers or {})
        return response

    @app.exception_handler(Exception)
    async def internal_error(_request, exc: Exception):
        # A fault of the server's, not of the request: said in the error body, the server serving on.
        log.error("request failed", exc_info=exc)
        return refused("internal", f"the server failed on this request ({exc}); the device is unaffected and "
                                   "other requests are served", 500)

    @app.exception_handler(_BodyTooLarge)
    async def too_large(_request, exc: _BodyTooLarge):
        return refused("too_large", str(exc.detail), 413)

    contract: dict = {}

    @app.get("/api/openapi.json", include_in_schema=False)
    async def openapi():
        if not contract:
            generated = get_openapi(title=app.title, version=app.version, description=app.description,
                                    routes=app.routes)
            contract.update(openapi_document(generated, service, token_required=token is not None))
        return JSONResponse(contract)

    @app.get("/docs", include_in_schema=False)
    async def api_docs(request: Request):
        # Swagger UI from the package (static/api-docs, copied there by the UI's build), with
        # nothing from the web (no validator badge); the token the page came with reaches the
        # document and the files it loads.
        if not (static_dir / "api-docs" / "swagger-ui-bundle.js").is_file():
            return refused("unavailable", "the API page is not built: run `make web` (npm) in the repository", 503)
        given = request.query_params.get("token")
        suffix = f"?token={quote(given)}" if given else ""
        page = get_swagger_ui_html(openapi_url=f"/api/openapi.json{suffix}", title="Digital Clay HTTP API",
                                   swagger_js_url=f"/api-docs/swagger-ui-bundle.js{suffix}",
                                   swagger_css_url=f"/api-docs/swagger-ui.css{suffix}", swagger_favicon_url="data:,",
                                   swagger_ui_parameters={"validatorUrl": None})
        return HTMLResponse(page.body)

    @app.get("/api/docs", include_in_schema=False)
    @app.get("/redoc", include_in_schema=False)
    async def api_docs_elsewhere():
        return RedirectResponse("/docs")

    @app.get("/api/state", response_model=StateResponse, summary="The device, its modes and what it shows")
    async def state():
        return StateResponse(device=service.info, modes=service.modes(), haptic_modes=service.haptic_modes(),
                             materials=service.materials(), mode=service.mode, haptic=service.haptic_state(),
                             material=service.material,
                             shape_mm=(service.shape_m.ravel() * 1e3).round(4).tolist(), supply=service.supply_state(),
                             loop=service.loop_health(), link=service.link_health(),
                             disabled_pins=service.disabled_pins(), drifted_pins=service.drifted_pins())

    @app.get("/api/telemetry", response_model=p.TelemetryFrame,
             summary="One telemetry frame: JSON, or binary as on the WebSocket with Accept: application/octet-stream",
             responses={**errors(s400="A pin off the device or an observer the device does not have"),
                        200: {"content": {"application/octet-stream": {}},
                              "description": "JSON (TelemetryFrame), or the WebSocket's binary telemetry message "
                                             "(docs/websocket.md) when the request accepts application/octet-stream"}})
    async def telemetry(request: Request, x: int = Query(0, ge=0), y: int = Query(0, ge=0), observer: str = "ekf"):
        pin = service.check_pin(x, y)
        if "application/octet-stream" in (request.headers.get("accept") or ""):
            return Response(service.telemetry_binary(pin, observer), media_type="application/octet-stream")
        return service.telemetry(pin, observer)

    @app.put("/api/shape", response_model=Ack, summary="Display a shape (heights in mm, flat row-major)",
             responses=errors(400, 409))
    async def put_shape(body: p.ShapeBody):
        return Ack(result=await _displaying(body.schedule, service.display, [h * 1e-3 for h in body.heights_mm],
                                            body.schedule, body.clip))

    @app.post("/api/shape/primitive", response_model=Ack, summary="Display a library shape",
              responses=errors(409, s400="An unknown shape or option, an option out of its range, or options that "
                                         "together leave the stroke (a peak below its base, a wave higher than the "
                                         "stroke); nothing changes"))
    async def post_primitive(body: p.PrimitiveBody):
        return Ack(result=await _displaying(body.schedule, service.primitive, body.name, body.params, body.schedule,
                                            body.clip))

    @app.post("/api/shape/braille", response_model=Ack, summary="Display text in six-dot Braille, centred",
              responses=errors(409, s400="A character other than a-z and space, more characters than the device's "
                                         "width fits, or a dot height outside the stroke; nothing changes"))
    async def post_braille(body: p.BrailleBody):
        return Ack(result=await _displaying(body.schedule, service.braille, body.text, body.raised_mm * 1e-3,
                                            body.schedule))

    @app.put("/api/shape/pin", response_model=Ack, summary="Set one pin's height in the displayed shape",
             responses=errors(400, 409))
    async def put_pin(body: p.PinHeightBody):
        return Ack(result=await _displaying(body.schedule, service.set_pin, body.x, body.y, body.height_mm * 1e-3,
                                            body.schedule))

    name_query = Query(None, description="The file's own name, quoted in error messages")
    schedule_query = Query("grouped", description="Refresh schedule: grouped, column (the thesis' column by "
                                                  "column), gradual, approximate-gradual or planned")
    low_query = Query(0.0, description="Height of black (image) or of the mesh's lowest point (fit), mm")
    high_query = Query(None, description="Height of white (image) or of the mesh's top (fit), mm; the stroke "
                                         "by default")

    @app.post("/api/shape/image", response_model=Ack,
              summary="Display an image (raw body): dark = low, white = high (invert swaps), transparent = low",
              responses=errors(409, s400="The body is empty or not an image, or low_mm is not below high_mm "
                                         "(0 <= low_mm < high_mm <= the stroke); nothing changes"))
    async def post_image(request: Request, invert: bool = False, low_mm: float = low_query,
                         high_mm: float | None = high_query, name: str | None = name_query,
                         schedule: p.Schedule = schedule_query,
                         show: bool = Query(True, description="false: only convert, returning the heights "
                                                              "(heights_mm, flat row-major) without displaying "
                                                              "them (an animation's frames)")):
        if show:
            service.check_display()
        heights = await run_in_threadpool(lambda data: service.read_upload(
            "image", data, name, invert=invert, low_mm=low_mm, high_mm=high_mm), await request.body())
        if not show:
            return Ack(result={"heights_mm": [round(float(h) * 1e3, 4) for h in np.ravel(heights)]})
        return Ack(result=await _displaying(schedule, service.display, heights, schedule, True))

    @app.post("/api/shape/stl", response_model=Ack,
              summary="Display the top surface of a mesh (raw STL body, mm unless units=m)",
              responses=errors(409, s400="The body is empty or not an STL mesh that can be read, or low_mm is not "
                                         "below high_mm (0 <= low_mm < high_mm <= the stroke); nothing changes"))
    async def post_stl(request: Request,
                       units: str = Query("mm", description="Unit of the file's coordinates: mm or m"),
                       fit: str = Query(
                           "auto", description="true: fit the surface to low_mm…high_mm (tallest point high); "
                                               "false: offset_mm + scale × height, in the file's units as "
                                               "`units` says (less the base a Digital Clay surface names); auto: a "
                                               "surface saved by Digital Clay at its own heights and units, any "
                                               "other mesh fitted. true/false also as 1/0, yes/no, on/off"),
                       invert: bool = Query(False, description="Upside down: the tallest point lowest"),
                       low_mm: float = low_query, high_mm: float | None = high_query,
                       scale: float = Query(1.0, description="Height factor without fit"),
                       offset_mm: float = Query(0.0, description="Height added without fit, mm"),
                       name: str | None = name_query,
                       schedule: p.Schedule = schedule_query,
                       clip: bool = Query(True, description="Clip heights outside the stroke to it (the answer's "
                                                           "clipped says how many pins); false refuses them")):
        service.check_display()
        heights = await run_in_threadpool(lambda data: service.read_upload(
            "stl", data, name, invert=invert, low_mm=low_mm, high_mm=high_mm, units=units,
            fit=_fit_choice(fit), scale=scale,
            offset_mm=offset_mm), await request.body())
        return Ack(result=await _displaying(schedule, service.display, heights, schedule, clip))

    @app.get("/api/shape.stl", summary="The target or measured surface as a binary STL (mm unless units=m)",
             response_class=Response, responses={**errors(400), 200: {"content": {"model/stl": {}},
                                                                      "description": "A binary STL"}})
    async def get_stl(source: str = "target", units: str = Query("mm", description="mm (default) or m"),
                      filename: str | None = Query(None, pattern=r"^[A-Za-z0-9][A-Za-z0-9._-]{0,100}\.stl$",
                                                   description="The name to save the file under (the page "
                                                               "dates it); digital-clay-SOURCE.stl by default")):
        data = await run_in_threadpool(service.stl, source, units)
        suffix = "" if units == "mm" else f"-{units}"
        name = filename or f"digital-clay-{source}{suffix}.stl"
        return Response(data, media_type="model/stl", headers={
            "Content-Disposition": f'attachment; filename="{name}"'})

    @app.post("/api/stop", response_model=Ack,
              summary="Stop everything: finger lifted, mode off (every valve closed, every column sealed)")
    async def post_stop():
        return Ack(result=service.stop_all())

    @app.post("/api/animation", response_model=Ack,
              summary="Play an animation: frames (mm) at a frame rate, through the matrix drive at the rate it allows",
              responses=errors(s400="Malformed frames, a frame out of the stroke or not finite, an fps out of range",
                               s409="The mode is off, or the device's loop is not running"))
    async def post_animation(body: p.AnimationBody):
        frames = [[v * 1e-3 for v in frame] for frame in body.frames_mm]
        return Ack(result=service.play_animation(frames, body.fps, body.loop, body.schedule))

    @app.get("/api/animation", summary="The animation playing: frames, fps, the frame shown, frames shown and complete")
    async def get_animation():
        return service.animation_state()

    @app.delete("/api/animation", response_model=Ack, summary="Stop the animation (the last frame shown stays)")
    async def delete_animation():
        return Ack(result=service.stop_animation())

    @app.put("/api/mode", response_model=Ack, summary="Switch the surface's mode (display or off)",
             responses=errors(400, s409="The device's loop is not running"))
    async def put_mode(body: p.ModeBody):
        return Ack(result=service.set_mode(body.mode))

    @app.get("/api/haptic", response_model=p.HapticInfo,
             summary="The haptic modes and materials with their parameters (SI), and those in force")
    async def get_haptic():
        return service.haptic_info()

    @app.put("/api/haptic", response_model=Ack,
             summary="Choose the haptic mode with its parameters (SI, by name; the rest at their defaults)",
             responses=errors(s400="Unknown mode or parameter, a value not finite or out of its range, shaping's "
                                   "push_speed below its still_speed, or a malformed body; the mode in force stays", s409="The device's loop is not running"))
    async def put_haptic(body: p.HapticBody):
        return Ack(result=service.set_haptic_mode(body.mode, body.params))

    @app.put("/api/material", response_model=Ack,
             summary="Give a material with its parameters (SI) to the whole surface or a region of pins",
             responses=errors(s400="Unknown material or parameter, a value not finite or out of its range, "
                                   "buckling's residual_force above its buckle_force, a region off the device, or "
                                   "a malformed body; nothing changes",
                              s409="The device's loop is not running"))
    async def put_material(body: p.MaterialBody):
        region = None if body.region is None else body.region.model_dump()
        return Ack(result=service.set_material(body.material, body.params, region))

    @app.get("/api/supply", response_model=p.SupplyState,
             summary="The supply line: pressure, setpoint and controller (psi), pump lost, what a setpoint may be")
    async def get_supply():
        return service.supply_state()

    @app.put("/api/supply", response_model=Ack,
             summary="Regulate the supply line's pressure at a setpoint or along a profile (psi gauge) with a controller",
             responses=errors(s400="Malformed body, a setpoint out of range or not finite, an unknown controller, "
                                   "or a profile whose times_s and profile_psi differ in length or whose times "
                                   "decrease; the present setpoint stays",
                              s409="The mode is off (the line stays on its regulator), or the loop is not running"))
    async def put_supply(body: p.SupplyBody):
        return Ack(result=service.set_supply(body.psi, body.controller, body.times_s, body.profile_psi))

    @app.delete("/api/supply", response_model=Ack, summary="Stop regulating: the supply line goes back on its regulator",
                responses=errors(s409="The device's loop is not running"))
    async def delete_supply():
        return Ack(result=service.release_supply())

    @app.post("/api/pins/recalibrate", response_model=Ack,
              summary="Give pins what the loop measured of their model in use (the drifted ones by default), "
                      "while the device runs",
              responses=errors(s404="A pin outside the device",
                               s409="A measured value outside what a pin can have (nothing is changed)"))
    async def recalibrate_pins(body: p.RecalibrateRequest):
        pins = None if body.pins is None else [(pin.x, pin.y) for pin in body.pins]
        return Ack(result=service.recalibrate_pins(pins, body.quantities))

    @app.post("/api/device/clear-fault", response_model=Ack,
              summary="Clear the latched fault of a device on a serial link (watchdog, emergency stop)",
              responses=errors(s409="The device is the twin (it has no device faults), or the loop is not "
                                    "running"))
    async def clear_fault():
        asked = service.clear_device_fault()
        # The loop's next command carries the request; the device's frames then say what it did.
        loop = asyncio.get_running_loop()
        deadline = loop.time() + CLEAR_WAIT_S
        while True:
            link = service.link_health()
            if not link.status.fault_latched or loop.time() >= deadline:
                break
            await asyncio.sleep(0.02)
        result = {**asked, "fault_latched": link.status.fault_latched, "status": link.status.model_dump()}
        if link.status.fault_latched:
            result["message"] = ("the device still reports a latched fault: an emergency stop stays latched until it "
                                 "is released, and a fault whose cause remains latches again")
        return Ack(result=result)

    def teleop_link():
        link = service.teleop
        if link is None:
            raise RequestError("this server is not teleoperating: start it with dclay teleop SCENE", "not_found", 404)
        return link

    @app.get("/api/teleop", response_model=p.TeleopState,
             summary="The teleoperation link and the remote scene (dclay teleop; active false on another server)")
    async def get_teleop():
        if service.teleop is None:
            return p.TeleopState(active=False, message="this server is not teleoperating: start it with dclay teleop "
                                                       "SCENE")
        return p.TeleopState(active=True, **_teleop_state(service.teleop.state()))

    @app.get("/api/teleop/geometry", response_model=list[p.TeleopGeom],
             summary="The remote scene's shapes, to draw with the poses of GET /api/teleop",
             responses=errors(s404="The server is not teleoperating", s409="The remote has not answered yet"))
    async def get_teleop_geometry():
        caps = teleop_link().capabilities
        if caps is None:
            raise RequestError("the remote has not answered yet", "unavailable", 409)
        return [p.TeleopGeom(id=g["id"], name=g["name"], type=g["type"], size_mm=[v * 1e3 for v in g["size"]],
                             rgba=g["rgba"], pin=g.get("pin")) for g in caps["geometry"]]

    @app.get("/api/teleop/events", summary="Latency events of both ends, wall clock ns (touch_start, remote_moved, "
                                           "remote_pressing, force_heard)",
             responses=errors(s404="The server is not teleoperating"))
    async def get_teleop_events():
        return await asyncio.to_thread(teleop_link().latency_events)

    @app.put("/api/teleop/carriage", response_model=Ack, summary="Move the remote's carriage (mm)",
             responses=errors(400, s404="The server is not teleoperating"))
    async def put_carriage(body: p.CarriageBody):
        link = teleop_link()
        try:
            link.move_carriage(body.x_mm * 1e-3, body.y_mm * 1e-3, body.z_mm * 1e-3)
        except ValueError as e:
            raise RequestError(str(e)) from None
        return Ack(result={"carriage_mm": [body.x_mm, body.y_mm, body.z_mm]})

    @app.post("/api/finger", response_model=Ack,
              summary="Press the simulated fingertip on a pin, to a depth (depth_mm) or with a force (force_n)",
              responses=errors(400, s409="The device is hardware (there is no simulated finger), or the loop is not "
                                         "running"))
    async def post_finger(body: p.PressBody):
        return Ack(result=service.press(body.x, body.y, body.depth_mm, body.radius_pins, body.force_n, body.ramp_s))

    @app.delete("/api/finger", response_model=Ack,
                summary="Lift the simulated fingertip (a force press lifts with a negative force, then frees the pins)")
    async def delete_finger():
        return Ack(result=service.release())

    limit_stops: set[asyncio.Task] = set()  # held here: the event loop keeps only weak references

    async def stop_at_limit(stream: Path):
        # The recording ends at its limit even if no one asks: its stream would grow on disk.
        await asyncio.sleep(service.record_limit_s)
        ended = service.stop_recording_at_limit(stream)
        if ended is not None:
            await run_in_threadpool(service.keep_recording, ended)

    @app.post("/api/recording/start", response_model=Ack,
              summary="Start recording (at the rate the array allows); it stops at the record limit",
              responses=errors(s409="A recording is already under way"))
    async def start_recording():
        started = service.start_recording()
        task = asyncio.create_task(stop_at_limit(service.recording_stream))
        limit_stops.add(task)
        task.add_done_callback(limit_stops.discard)
        return Ack(result=started)

    @app.post("/api/recording/stop", response_model=Ack, summary="Stop recording; keep it for download",
              responses=errors(s409="No recording is under way"))
    async def stop_recording():
        stream = service.stop_recording()
        return Ack(result=await run_in_threadpool(service.keep_recording, stream))

    @app.get("/api/recording.parquet", summary="The last finished recording (Parquet, SI units)",
             response_class=Response, responses={**errors(s404="No recording has been finished yet"),
                                                 200: {"content": {"application/vnd.apache.parquet": {}},
                                                       "description": "The recording (Parquet)"}})
    async def get_recording():
        handle = service.open_last_recording()
        if handle is None:
            return refused("unavailable", "no recording has been finished yet", 404)
        size = os.fstat(handle.fileno()).st_size

        def chunks():
            with handle:
                while chunk := handle.read(1 << 20):
                    yield chunk

        return StreamingResponse(chunks(), media_type="application/vnd.apache.parquet",
                                 headers={"content-length": str(size),
                                          "content-disposition": 'attachment; filename="digital-clay.parquet"'})

    @app.post("/api/replay", summary="A recording (raw Parquet body) as frames for replay in the UI (mm, N)",
              responses=errors(s400="The body is empty, not a Parquet file, not a Digital Clay recording, or one of "
                                    "another device's size; or rate_hz out of [1, 60]"))
    async def post_replay(request: Request, name: str | None = Query(None, description="The file's own name"),
                          rate_hz: float = Query(30.0, description="Frames per second of recording time, 1–60")):
        return await run_in_threadpool(service.replay, await request.body(), name, rate_hz)

    @app.get("/api/recording/replay", summary="The last finished recording as frames for replay in the UI (mm, N)",
             responses=errors(s400="rate_hz out of [1, 60]", s404="No recording has been finished yet"))
    async def get_replay(rate_hz: float = Query(30.0, description="Frames per second of recording time, 1–60")):
        handle = service.open_last_recording()
        if handle is None:
            return refused("unavailable", "no recording has been finished yet: start and stop one first", 404)

        def replay():
            with handle:
                return service.replay(handle.read(), "the last recording", rate_hz)

        return await run_in_threadpool(replay)

    @app.get("/api/websocket.schema.json", summary="JSON Schema of the WebSocket messages")
    async def ws_schema():
        return JSONResponse(json.loads(p.SCHEMA_PATH.read_text()))

    @app.websocket("/api/ws")
    async def websocket(ws: WebSocket):
        await _session(ws, service)

    if (static_dir / "index.html").is_file():
        app.mount("/", StaticFiles(directory=static_dir, html=True), name="ui")
    else:
        @app.get("/", include_in_schema=False)
        async def not_built():
            return refused("unavailable", "the browser UI is not built: run `make web` (npm) in the repository", 503)

    methods: dict[str, list[str]] = {}
    for route in app.routes:
        if route.path.startswith("/api/") and getattr(route, "methods", None):
            methods.setdefault(route.path, []).extend(sorted(route.methods))
    return Guard(app, token, allowed_origins, allowed_hosts,
                 methods={path: tuple(dict.fromkeys(found)) for path, found in methods.items()})


def _supply_usage(service: DeviceService) -> str:
    """What a supply setpoint body takes."""
    spec = service.supply_spec()
    names = [f'"{c.name}"' for c in spec.controllers]
    names[0] += " (if omitted)"
    return (f'send {{"psi": a number in [{spec.min_psi:.2f}, {spec.max_psi:.2f}] psi (gauge), "controller": '
            f'{" or ".join(names)}}}, or a profile: "times_s" (s from now, non-decreasing) with "profile_psi" '
            '(one setpoint per time) instead of "psi"')


def _haptic_usage(path_or_type: str) -> str | None:
    """What a haptic mode or material body takes (for a malformed one), or None for others."""
    from .. import haptics

    if path_or_type in ("/api/haptic", "haptic"):
        return (f'send {{"mode": one of {", ".join(haptics.MODES)}, "params": {{name: value in SI units, flags '
                'true/false}}}}; GET /api/haptic lists each mode\'s parameters with their units and ranges')
    if path_or_type in ("/api/material", "material"):
        return (f'send {{"material": one of {", ".join(haptics.MATERIALS)}, "params": {{name: value in SI units}}, '
                '"region": {"x", "y", "width", "height"} in pins (the whole surface if omitted)}; GET /api/haptic '
                'lists each material\'s parameters with their units and ranges')
    return None


def _fit_choice(fit: str) -> bool | str:
    """The ``fit`` query of a mesh upload: ``"auto"``, or a boolean in one of its usual
    spellings (:data:`FIT_TRUE`, :data:`FIT_FALSE`, as the API's document lists them); anything
    else is refused naming what is taken."""
    if fit == "auto":
        return "auto"
    if fit in FIT_TRUE:
        return True
    if fit in FIT_FALSE:
        return False
    raise RequestError(f"fit = {fit!r} is not understood; fit: auto, true or false (also 1/0, yes/no, on/off)")


def _seen_seq(raw: str) -> int | None:
    """The seq of a well-formed ``seen`` message (:class:`protocol.SeenMessage`), else None
    (every other message, a malformed ``seen`` included, takes the commands' path)."""
    if '"seen"' not in raw or len(raw) > p.MAX_MESSAGE_BYTES:
        return None
    try:
        return p.SeenMessage.model_validate_json(raw).seq
    except ValidationError:
        return None


async def _session(ws: WebSocket, service: DeviceService) -> None:
    """One WebSocket client: telemetry out at its rate, commands in, errors as frames."""
    await ws.accept()
    send_lock = asyncio.Lock()
    subscription = {"rate_hz": 30.0, "pin": (0, 0), "observer": "ekf"}
    bucket = TokenBucket(p.RATE_PER_S, p.RATE_BURST)
    pressed = False
    # The frames sent and not yet seen (seq, when sent), once the client says what it has seen.
    unseen: collections.deque[tuple[int, float]] | None = None

    async def send(model: BaseModel):
        async with send_lock:
            await ws.send_text(model.model_dump_json())

    async def send_telemetry():
        now = time.monotonic()
        if unseen is not None:
            while unseen and now - unseen[0][1] > p.UNSEEN_FORGOTTEN_S:
                unseen.popleft()  # lost on the way (or not decodable): not waited for any longer
            if len(unseen) >= p.FRAMES_IN_FLIGHT:
                return  # the client is behind: the next frame it gets is the newest, not a backlog
        frame = service.telemetry_binary(subscription["pin"], subscription["observer"])
        if unseen is not None:
            unseen.append((service.telemetry_seq, now))
        async with send_lock:
            await ws.send_bytes(frame)

    async def stream():
        # Frames on a grid of absolute times, so that building and sending them does not slow
        # the rate; a late frame is sent at once and the grid moves on (no burst). Telemetry is
        # binary (protocol.encode_telemetry); everything else is JSON text.
        loop = asyncio.get_running_loop()
        due = loop.time()
        while True:
            try:
                await send_telemetry()
            except (WebSocketDisconnect, RuntimeError):
                return  # the client went away; the receiving side ends the session
            due = max(due + 1.0 / subscription["rate_hz"], loop.time())
            await asyncio.sleep(due - loop.time())

    await send(p.HelloFrame(session=service.session, device=service.info, modes=service.modes(),
                            haptic_modes=service.haptic_modes(),
                            materials=service.materials(),
                            observers=service.observers, primitives=service.primitives(),
                            supply=service.supply_spec(), limits=p.Limits()))
    streamer = asyncio.create_task(stream())
    try:
        while True:
            message = await ws.receive()
            if message["type"] == "websocket.disconnect":
                break
            raw = message.get("text")
            if raw is None:
                raw = (message.get("bytes") or b"").decode("utf-8", errors="replace")
            seen = _seen_seq(raw)
            if seen is not None:
                if unseen is None:
                    unseen = collections.deque()
                while unseen and unseen[0][0] <= seen:
                    unseen.popleft()
                continue
            if len(raw.encode()) > p.MAX_MESSAGE_BYTES:
                await send(p.ErrorFrame(error="too_large", message=f"message of {len(raw.encode())} bytes; "
                                        f"at most {p.MAX_MESSAGE_BYTES} are taken"))
                continue
            if not bucket.take():
                await send(p.ErrorFrame(error="rate_limited", message=f"more than {p.RATE_PER_S:g} messages/s "
                                        f"(burst {p.RATE_BURST:g}); this one was dropped"))
                continue
            try:
                data = json.loads(raw)
            except json.JSONDecodeError as e:
                await send(p.ErrorFrame(error="malformed", message=f"not JSON: {e}"))
                continue
            ref = data.get("id") if isinstance(data, dict) and isinstance(data.get("id"), (int, str)) else None
            try:
                command = p.client_message.validate_python(data)
            except ValidationError as e:
                message = _validation_message(e)
                if isinstance(data, dict) and data.get("type") == "supply":
                    message = f"{message}; {_supply_usage(service)}"
                elif isinstance(data, dict) and _haptic_usage(str(data.get("type"))):
                    message = f"{message}; {_haptic_usage(str(data.get('type')))}"
                await send(p.ErrorFrame(id=ref, error="invalid", message=message))
                continue
            try:
                result = await _dispatch(command, service, subscription)
            except RequestError as e:
                await send(p.ErrorFrame(id=ref, error=e.kind, message=str(e)))
                continue
            if isinstance(command, p.PressMessage):
                pressed = True
            elif isinstance(command, (p.ReleaseMessage, p.StopMessage)):
                pressed = False
            if isinstance(command, p.PingMessage):
                await send(p.PongFrame(id=command.id))
            else:
                await send(p.AckFrame(id=command.id, result=result))
    except WebSocketDisconnect:
        pass
    finally:
        streamer.cancel()
        if pressed:  # a client that goes away lifts its finger
            service.release()


async def _displaying(schedule: str, show, *args):
    """Call ``show(*args)`` (a display of the service): on the event loop, or, for the planned
    schedule, whose plan is a search of up to seconds, on a worker thread, so that telemetry and
    other requests go on meanwhile."""
    if schedule == "planned":
        return await run_in_threadpool(show, *args)
    return show(*args)


async def _dispatch(command, service: DeviceService, subscription: dict) -> dict:
    if isinstance(command, p.DisplayMessage):
        return await _displaying(command.schedule, service.display, [h * 1e-3 for h in command.heights_mm],
                                 command.schedule, command.clip)
    if isinstance(command, p.PrimitiveMessage):
        return await _displaying(command.schedule, service.primitive, command.name, command.params, command.schedule)
    if isinstance(command, p.ModeMessage):
        return service.set_mode(command.mode)
    if isinstance(command, p.HapticMessage):
        return service.set_haptic_mode(command.mode, command.params)
    if isinstance(command, p.MaterialMessage):
        region = None if command.region is None else command.region.model_dump()
        return service.set_material(command.material, command.params, region)
    if isinstance(command, p.PressMessage):
        return service.press(command.x, command.y, command.depth_mm, command.radius_pins, command.force_n,
                             command.ramp_s)
    if isinstance(command, p.ReleaseMessage):
        return service.release()
    if isinstance(command, p.StopMessage):
        return service.stop_all()
    if isinstance(command, p.SupplyMessage):
        return service.set_supply(command.psi, command.controller, command.times_s, command.profile_psi)
    if isinstance(command, p.SupplyReleaseMessage):
        return service.release_supply()
    if isinstance(command, p.SubscribeMessage):
        if not p.MIN_RATE_HZ <= command.rate_hz <= p.MAX_RATE_HZ:
            raise RequestError(f"rate_hz = {command.rate_hz} must be in [{p.MIN_RATE_HZ:g}, {p.MAX_RATE_HZ:g}]")
        observer = service.check_observer(command.observer)
        pin = service.check_pin(command.x, command.y)
        subscription.update(observer=observer, pin=pin, rate_hz=float(command.rate_hz))
        return {"rate_hz": command.rate_hz, "x": command.x, "y": command.y, "observer": command.observer}
    return {}
