"""The HTTP API's contract: the OpenAPI document of one served device, exact.

FastAPI writes the document from the request models (:mod:`.protocol`), which are the device's
in general terms (a shape is a list of numbers). :func:`openapi_document` then states what
this server enforces on this device, so that a client generated from it, or a fuzzer reading
it, sends what the server takes:

* every status an operation answers, each with the one error body (:class:`~.protocol.ErrorBody`):
  the operation's own (400 invalid, 404 nothing to give, 409 not now), the guard's (401
  without the token, 403 from another host or origin, and on changing requests 413 too large,
  415 wrong content type, 429 too many) and 500, the server's own failure;
* the device's sizes and ranges: as many heights as pins, each within the stroke, pins on the
  device, a region that fits, every mode's, material's and library shape's parameters by name
  with their ranges, the supply's setpoints and controllers, the observers;
* the alternatives a body takes as ``oneOf`` (a press by depth or by force, one setpoint or a
  profile), the uploads' raw bodies and their content types, the schedules this device takes,
  and the token's two forms as security schemes.

What JSON Schema cannot say is said in the operation's 400 description: that ``low_mm`` is
below ``high_mm``, that a profile has as many times as setpoints, that a library shape's
options together stay within the stroke, that shaping's ``push_speed`` is at least its
``still_speed`` and buckling's ``residual_force`` at most its ``buckle_force``, and that an
upload's bytes are an image, an STL or a recording.
"""

from __future__ import annotations

import copy
import math

from .. import refresh_bound, shapes
from .protocol import MAX_PRESS_DEPTH_MM, MAX_PRESS_FORCE_N, MAX_PRESS_RAMP_S, SUPPLY_PROFILE_POINTS, ErrorBody
from .service import BRAILLE_MIN_RAISED_M, DeviceService

#: The guard's refusals (:class:`~.app.Guard`), by status.
GUARD_ERRORS = {
    401: "The server has a token and the request did not carry it (Authorization: Bearer TOKEN or ?token=)",
    403: "The Host header does not name this server, or the request came from another site's page (Origin)",
    500: "The server failed on the request (a fault of its own, said in the message); the device is unaffected",
}
#: The guard's refusals of a request that changes something.
CHANGING_ERRORS = {
    413: "The body is larger than this operation takes",
    415: "The body's content type is not one this operation takes",
    429: "More requests per second than a client may send; the Retry-After header says in how many seconds to try again",
}
#: What an operation's own statuses mean when the route does not say more.
DEFAULT_ERRORS = {
    400: "A parameter or the body is malformed or out of range; the message says which and what is allowed. "
         "Nothing changes",
    409: "Not now: the mode is off, the device's loop is not running, or the device is not one that can do this",
}
#: What the uploads' raw bodies are.
UPLOAD_BODIES = {
    "/api/shape/image": "An image file (PNG, JPEG, GIF, BMP, TIFF or WebP)",
    "/api/shape/stl": "An STL mesh, binary or text",
    "/api/replay": "A recording saved by this server or Device.recording().save (Parquet)",
}


def errors(*statuses: int, **described: str) -> dict:
    """The ``responses`` of a route for its own error statuses, each with the error body:
    ``errors(400, 409)``, or with the route's own words, ``errors(s400="…")``."""
    out = {status: {"model": ErrorBody, "description": DEFAULT_ERRORS[status]} for status in statuses}
    for key, text in described.items():
        out[int(key.lstrip("s"))] = {"model": ErrorBody, "description": text}
    return out


def _number(low: float | None = None, high: float | None = None, **more) -> dict:
    schema = {"type": "number", **more}
    if low is not None:
        schema["minimum"] = low
    if high is not None:
        schema["maximum"] = high
    return schema


def _integer(low: int, high: int, **more) -> dict:
    return {"type": "integer", "minimum": low, "maximum": high, **more}


def _catalog_branches(key: str, choices) -> list[dict]:
    """One ``oneOf`` branch per mode or material: its name and its parameters by name, each with
    its range (a flag true/false or 1/0), no others."""
    branches = []
    for choice in choices:
        params = {}
        for q in choice.params:
            if q.unit == "flag":
                params[q.name] = {"anyOf": [{"type": "boolean"}, {"enum": [0, 1]}], "description": q.doc}
            else:
                params[q.name] = _number(q.min, q.max, description=f"{q.doc}, {q.unit}")
        branches.append({"properties": {key: {"const": choice.name},
                                        "params": {"type": "object", "properties": params,
                                                   "additionalProperties": False}}})
    return branches


def _region(rows: int, cols: int) -> dict:
    """A rectangle of pins that fits on the device: for each first column the widths that fit,
    for each first row the heights."""
    return {
        "allOf": [
            {"anyOf": [{"properties": {"x": {"const": x}, "width": _integer(1, cols - x)}} for x in range(cols)]},
            {"anyOf": [{"properties": {"y": {"const": y}, "height": _integer(1, rows - y)}} for y in range(rows)]},
        ],
    }


def _schedules(service) -> list[str]:
    """The refresh schedules this device takes: the planned one searches every set of open
    columns, so only up to ``refresh_bound.MATRIX_BOUND_MAX_COLS`` columns."""
    from ..device import SCHEDULES

    return [s for s in SCHEDULES if s != "planned" or service.device.cols <= refresh_bound.MATRIX_BOUND_MAX_COLS]


def _refine_bodies(schemas: dict, service) -> None:
    rows, cols, pins = service.device.rows, service.device.cols, service.device.pins
    stroke_mm = service.device.params["pin"]["stroke_m"] * 1e3
    height = _number(0.0, stroke_mm)
    on_device = {"x": _integer(0, cols - 1, description="Pin column"),
                 "y": _integer(0, rows - 1, description="Pin row")}

    shape = schemas["ShapeBody"]
    shape["properties"]["heights_mm"].update(minItems=pins, maxItems=pins)
    shape["anyOf"] = [
        {"properties": {"clip": {"const": False}, "heights_mm": {"items": height}}},
        {"properties": {"clip": {"const": True}}, "required": ["clip"]},
    ]

    for body in ("ShapeBody", "AnimationBody", "PrimitiveBody", "PinHeightBody", "BrailleBody"):
        schedule = schemas[body]["properties"]["schedule"]
        schedule.pop("$ref", None)
        schedule.update(type="string", enum=_schedules(service))

    animation = schemas["AnimationBody"]["properties"]
    animation["frames_mm"].update(minItems=1, maxItems=DeviceService.MAX_ANIMATION_FRAMES,
                                  items={"type": "array", "items": height, "minItems": pins, "maxItems": pins})
    animation["fps"].update(_number(*DeviceService.ANIMATION_FPS))

    schemas["PinHeightBody"]["properties"].update(on_device, height_mm=_number(0.0, stroke_mm,
                                                                               description="Target height, mm"))
    schemas["ModeBody"]["properties"]["mode"]["enum"] = [c.name for c in service.modes()]

    primitive = schemas["PrimitiveBody"]
    primitive["oneOf"] = []
    for spec in service.primitives():
        params = {}
        for q in spec.params:
            kind = _integer(int(q.min), int(q.max)) if q.step == 1 else _number(q.min, q.max)
            what = {"mm": "a height, mm", "pins": "a length, pins"}.get(q.unit, "a whole number" if q.step == 1
                                                                        else "a number")
            params[q.name] = {**kind, "description": what}
        primitive["oneOf"].append({"properties": {"name": {"const": spec.name},
                                                  "params": {"type": "object", "properties": params,
                                                             "additionalProperties": False}}})

    haptic = schemas["HapticBody"]
    haptic["properties"]["mode"]["enum"] = [c.name for c in service.haptic_modes()]
    haptic["oneOf"] = _catalog_branches("mode", service.haptic_modes())
    material = schemas["MaterialBody"]
    material["properties"]["material"]["enum"] = [c.name for c in service.materials()]
    material["oneOf"] = _catalog_branches("material", service.materials())
    region = schemas["RegionBody"]
    region["properties"].update(on_device, width=_integer(1, cols, description="Columns"),
                                height=_integer(1, rows, description="Rows"))
    region.update(_region(rows, cols))

    press = schemas["PressBody"]
    press["properties"].update(on_device)
    press["properties"]["radius_pins"].update(_number(0.0, 3.0))
    press["oneOf"] = [
        {"required": ["depth_mm"], "properties": {"depth_mm": _number(0.0, MAX_PRESS_DEPTH_MM),
                                                  "force_n": {"type": "null"}, "ramp_s": {"const": 0}}},
        {"required": ["force_n"], "properties": {"force_n": _number(0.0, MAX_PRESS_FORCE_N),
                                                 "depth_mm": {"type": "null"},
                                                 "ramp_s": _number(0.0, MAX_PRESS_RAMP_S)}},
    ]

    # Braille: the letters and the space, as many characters as the device's width fits.
    braille = schemas["BrailleBody"]["properties"]
    braille["text"].update(pattern="^[A-Za-z ]+$", minLength=1, maxLength=max(shapes.braille_fits(rows, cols), 1))
    braille["raised_mm"].update(_number(BRAILLE_MIN_RAISED_M * 1e3, stroke_mm))

    spec = service.supply_spec()
    # Rounded inwards: every value the document allows, the server takes.
    setpoint = _number(math.ceil(spec.min_psi * 1e6) / 1e6, math.floor(spec.max_psi * 1e6) / 1e6)
    supply = schemas["SupplyBody"]
    supply["properties"]["controller"]["enum"] = [c.name for c in spec.controllers]
    supply["oneOf"] = [
        {"required": ["psi"], "properties": {"psi": setpoint, "times_s": {"type": "null"},
                                             "profile_psi": {"type": "null"}}},
        {"required": ["times_s", "profile_psi"],
         "properties": {"psi": {"type": "null"},
                        "times_s": {"type": "array", "items": _number(0.0), "minItems": 1,
                                    "maxItems": SUPPLY_PROFILE_POINTS},
                        "profile_psi": {"type": "array", "items": setpoint, "minItems": 1,
                                        "maxItems": SUPPLY_PROFILE_POINTS}}},
    ]


def _refine_queries(paths: dict, service) -> None:
    from .app import FIT_FALSE, FIT_TRUE

    rows, cols = service.device.rows, service.device.cols
    stroke_mm = service.device.params["pin"]["stroke_m"] * 1e3
    limits = {
        ("/api/telemetry", "x"): _integer(0, cols - 1),
        ("/api/telemetry", "y"): _integer(0, rows - 1),
        ("/api/telemetry", "observer"): {"type": "string", "enum": list(service.observers)},
        ("/api/shape.stl", "source"): {"type": "string", "enum": ["target", "measured"]},
        ("/api/shape.stl", "units"): {"type": "string", "enum": list(shapes.STL_UNITS)},
        ("/api/shape/stl", "units"): {"type": "string", "enum": list(shapes.STL_UNITS)},
        ("/api/shape/stl", "fit"): {"type": "string", "enum": ["auto", *FIT_TRUE, *FIT_FALSE]},
        ("/api/shape/stl", "scale"): _number(exclusiveMinimum=0.0, high=1e6),
        ("/api/shape/stl", "offset_mm"): _number(-stroke_mm, stroke_mm),
        ("/api/replay", "rate_hz"): _number(1.0, 60.0),
        ("/api/recording/replay", "rate_hz"): _number(1.0, 60.0),
    }
    for path in ("/api/shape/image", "/api/shape/stl"):
        limits[(path, "schedule")] = {"type": "string", "enum": _schedules(service)}
        limits[(path, "low_mm")] = _number(0.0, exclusiveMaximum=stroke_mm)
        limits[(path, "high_mm")] = {"anyOf": [_number(high=stroke_mm, exclusiveMinimum=0.0), {"type": "null"}]}
    for path, operations in paths.items():
        for operation in operations.values():
            for parameter in operation.get("parameters", []):
                limit = limits.get((path, parameter["name"]))
                if limit is not None:
                    kept = {k: v for k, v in parameter["schema"].items() if k in ("default", "description", "title")}
                    if "anyOf" in limit:
                        kept.pop("default", None)
                    parameter["schema"] = {**limit, **kept}


def openapi_document(document: dict, service, token_required: bool = False) -> dict:
    """FastAPI's ``document`` made exact for ``service``'s device (see the module's doc); with
    ``token_required``, every operation needs the server's token (a bearer header or the
    ``token`` query)."""
    from .app import REPLAY_TYPES, UPLOAD_TYPES

    document = copy.deepcopy(document)
    components = document.setdefault("components", {})
    schemas = components.setdefault("schemas", {})
    components["securitySchemes"] = {
        "bearer": {"type": "http", "scheme": "bearer", "description": "Authorization: Bearer TOKEN"},
        "token": {"type": "apiKey", "in": "query", "name": "token", "description": "?token=TOKEN (the page, "
                                                                                    "downloads, the WebSocket)"},
    }
    if token_required:
        document["security"] = [{"bearer": []}, {"token": []}]
    for generic in ("HTTPValidationError", "ValidationError"):
        schemas.pop(generic, None)
    schemas["ErrorBody"] = ErrorBody.model_json_schema(ref_template="#/components/schemas/{model}")
    error = {"application/json": {"schema": {"$ref": "#/components/schemas/ErrorBody"}}}
    _refine_bodies(schemas, service)
    _refine_queries(document["paths"], service)
    for path, operations in document["paths"].items():
        for method, operation in operations.items():
            responses = operation.setdefault("responses", {})
            responses.pop("422", None)  # every malformed request is a 400 with the error body
            guard = dict(GUARD_ERRORS)
            if method != "get":
                guard.update(CHANGING_ERRORS)
            if operation.get("parameters") or operation.get("requestBody"):
                responses.setdefault("400", {"description": DEFAULT_ERRORS[400]})
            for status, text in guard.items():
                responses.setdefault(str(status), {"description": text})
            for status, response in responses.items():
                if status[0] in "45":
                    response["content"] = error
            if path in UPLOAD_BODIES:
                # The content types the guard takes for it ("image/" is any image type).
                types = REPLAY_TYPES if path == "/api/replay" else UPLOAD_TYPES
                operation["requestBody"] = {"required": True, "description": UPLOAD_BODIES[path], "content": {
                    (f"{t}*" if t.endswith("/") else t): {"schema": {"type": "string", "format": "binary"}}
                    for t in types}}
    return document
