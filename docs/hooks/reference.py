"""MkDocs hooks of the documentation site (``make docs``).

* Reference pages generated from the sources: a page's marker ``<!-- reference:NAME -->`` is
  replaced by the CLI's help (``cli``), every device-file key (``device-file``), the HTTP
  operations of the served twin's OpenAPI document (``http``) and the WebSocket messages
  (``websocket``).
* The Rust crates' rustdoc (``cargo doc``, in ``target/doc``) is published under ``rust/``.
* The build fails, naming them, on public items of the documented modules without a docstring.
"""

from __future__ import annotations

import json
import os
import re
from pathlib import Path

from mkdocs.exceptions import PluginError
from mkdocs.structure.files import File

ROOT = Path(__file__).resolve().parents[2]
RUSTDOC = ROOT / "target" / "doc"
#: The modules of the Python API reference, checked for docstrings.
DOCUMENTED = ("digital_clay", "device", "recording", "shapes", "remote", "haptics", "units", "estimation",
              "calibrate", "check", "refresh_bound", "reference", "_devices", "design.models", "design.identify",
              "design.observers", "design.observer_gains", "design.feedforward", "design.device_file",
              "server.process", "server.protocol", "server.app", "server.contract", "net.launch", "net.session")


def undocumented(package_name: str = "digital_clay", search_path: Path = ROOT / "python",
                 modules: tuple[str, ...] = DOCUMENTED) -> list[str]:
    """Public classes, functions, methods and properties of ``modules`` (of ``package_name``,
    found in ``search_path``; the package itself as its own name) without a docstring."""
    import griffe

    package = griffe.load(package_name, search_paths=[str(search_path)], allow_inspection=False)
    missing: list[str] = []

    def walk(obj) -> None:
        for name, member in obj.members.items():
            if name.startswith("_") or member.is_alias or member.is_module:
                continue
            if member.is_class or member.is_function or (member.is_attribute and "property" in member.labels):
                if not member.docstring:
                    missing.append(member.path)
                if member.is_class:
                    walk(member)

    for module in modules:
        walk(package if module == package_name else package[module])
    return missing


def on_pre_build(config) -> None:
    missing = undocumented()
    if missing:
        raise PluginError(f"{len(missing)} public items have no docstring: {', '.join(missing)}")
    if not (RUSTDOC / "clay_core" / "index.html").is_file():
        raise PluginError(f"the crates' rustdoc is missing ({RUSTDOC}): `make docs` runs cargo doc first")


def on_files(files, config):
    # rustdoc's pages, fonts, scripts and search index, under rust/.
    # (Markdown files there are the fonts' licences, which would be taken as pages.)
    for path in RUSTDOC.rglob("*"):
        if path.is_file() and not path.name.startswith(".") and path.suffix != ".md":
            files.append(File.generated(config, f"rust/{path.relative_to(RUSTDOC).as_posix()}", abs_src_path=str(path)))
    return files


def on_page_markdown(markdown: str, page, config, files) -> str:
    for name, render in (("cli", cli_reference), ("device-file", device_file_reference),
                         ("http", http_reference), ("websocket", websocket_reference)):
        marker = f"<!-- reference:{name} -->"
        if marker in markdown:
            markdown = markdown.replace(marker, render())
    return markdown


# --- the command line ------------------------------------------------------------------------

def cli_reference() -> str:
    """Every ``dclay`` command's help, as ``dclay COMMAND --help`` prints it."""
    import argparse

    from digital_clay.cli import build_parser

    os.environ["COLUMNS"] = "100"
    parser = build_parser()
    out = ["```text", parser.format_help().rstrip(), "```"]
    commands = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    for name, sub in commands.choices.items():
        out += ["", f"## dclay {name}", "", "```text", sub.format_help().rstrip(), "```"]
        nested = [a for a in sub._actions if isinstance(a, argparse._SubParsersAction)]
        for group in nested:
            for inner, subsub in group.choices.items():
                out += ["", f"### dclay {name} {inner}", "", "```text", subsub.format_help().rstrip(), "```"]
    return "\n".join(out)


# --- the device file -------------------------------------------------------------------------

PARAMS_RS = ROOT / "crates" / "clay-core" / "src" / "params.rs"


def _rust_structs(source: str) -> dict[str, tuple[str, list[tuple[str, str, str]]]]:
    """The structs of ``params.rs``: name → (its doc, [(key as the file spells it, Rust type,
    the field's doc)]), from the source's doc comments and serde renames."""
    structs: dict[str, tuple[str, list[tuple[str, str, str]]]] = {}
    doc: list[str] = []
    rename = None
    current = None
    for line in source.splitlines():
        stripped = line.strip()
        if stripped.startswith("///"):
            doc.append(stripped[3:].strip())
        elif header := re.match(r"pub struct (\w+) \{", stripped):
            current = header.group(1)
            structs[current] = (" ".join(doc), [])
            doc = []
        elif current and (renamed := re.match(r'#\[serde\(.*rename = "([^"]+)"', stripped)):
            rename = renamed.group(1)
        elif current and (field := re.match(r"pub (\w+): (.+),$", stripped)):
            structs[current][1].append((rename or field.group(1), field.group(2), " ".join(doc)))
            doc, rename = [], None
        elif stripped == "}":
            current, doc = None, []
        elif not stripped.startswith("#["):
            doc = []
    return structs


def _inner_type(rust: str) -> str:
    """``Option<Vec<RowFlow>>`` → ``RowFlow``."""
    while (m := re.match(r"(?:Option|Vec)<(.+)>$", rust)):
        rust = m.group(1)
    return rust


def _device_values(path: Path) -> dict[tuple[str, str], str]:
    """(section, key) → the value as written, of one device file."""
    values: dict[tuple[str, str], str] = {}
    section = ""
    for line in path.read_text().splitlines():
        stripped = line.split(" #")[0].strip()
        if header := re.match(r"\[\[?([^\]]+)\]\]?", stripped):
            section = header.group(1)
        elif "=" in stripped and section and not stripped.startswith("#"):
            key, _, value = stripped.partition("=")
            values.setdefault((section, key.strip()), value.strip())
    return values


def device_file_reference() -> str:
    """Every key a device file takes, by section, as ``clay_core::params`` defines and documents
    it (the unit in its doc and in its name), with each shipped device's value. A key without
    a doc comment fails the build, naming it."""
    structs = _rust_structs(PARAMS_RS.read_text())
    files = sorted((ROOT / "devices").glob("*.toml"))
    values = {path.stem: _device_values(path) for path in files}
    names = list(values)
    out: list[str] = []
    undocumented: list[str] = []

    def table(section: str, struct: str, depth: int) -> None:
        doc, fields = structs[struct]
        out.extend(["", f"{'#' * depth} `[{section}]`", "", doc, "",
                    f"| key | meaning | {' | '.join(names)} |", f"|---|---|{'---|' * len(names)}"])
        nested = []
        for key, rust, text in fields:
            if not text:
                undocumented.append(f"{section}.{key}")
            inner = _inner_type(rust)
            if inner in structs:
                nested.append((f"{section}.{key}", inner))
                continue
            cells = []
            for name in names:
                value = values[name].get((section, key), "")
                cells.append(f"`{value.replace('|', '/')[:40]}`" if value else "—")
            out.append(f"| `{key}` | {text.replace('|', '/')} | {' | '.join(cells)} |")
        for sub, inner in nested:
            table(sub, inner, depth + 1)

    for section, rust, _ in structs["DeviceFile"][1]:
        table(section, _inner_type(rust), 2)
    if undocumented:
        raise PluginError(f"device-file keys without a doc comment in {PARAMS_RS.name}: {', '.join(undocumented)}")
    return "\n".join(out)


# --- the HTTP API ----------------------------------------------------------------------------

def _schema_text(schema: dict) -> str:
    """A schema as a reader says it: ``number (minimum 0, maximum 48)``, ``array of …, 25 items``."""
    if "$ref" in schema:
        return f"`{schema['$ref'].rsplit('/', 1)[-1]}`"
    if "anyOf" in schema:
        return " or ".join(_schema_text(s) for s in schema["anyOf"])
    if "const" in schema:
        return f"`{json.dumps(schema['const'])}`"
    if "enum" in schema:
        return "one of " + ", ".join(f"`{v}`" for v in schema["enum"])
    text = schema.get("type", "any")
    if text == "array":
        count = ""
        if "minItems" in schema and schema.get("minItems") == schema.get("maxItems"):
            count = f", {schema['minItems']} items"
        elif "minItems" in schema or "maxItems" in schema:
            count = f", {schema.get('minItems', 0)}–{schema.get('maxItems', '…')} items"
        return f"array of {_schema_text(schema.get('items', {}))}{count}"
    bounds = [f"{k} {schema[k]:g}" for k in ("minimum", "exclusiveMinimum", "maximum", "exclusiveMaximum")
              if k in schema]
    return f"{text} ({', '.join(bounds)})" if bounds else str(text)


def _body_reference(name: str, schemas: dict) -> list[str]:
    """A request body's fields and, for a body of alternatives, each alternative's."""
    schema = schemas[name]
    out = ["| field | takes | meaning |", "|---|---|---|"]
    required = set(schema.get("required", []))
    for field, spec in schema.get("properties", {}).items():
        takes = _schema_text(spec) + (" (required)" if field in required else "")
        out.append(f"| `{field}` | {takes} | {' '.join(spec.get('description', '').split()).replace('|', '/')} |")
        if "$ref" in spec or any("$ref" in s for s in spec.get("anyOf", [])):
            inner = spec.get("$ref") or next(s["$ref"] for s in spec["anyOf"] if "$ref" in s)
            nested = schemas[inner.rsplit("/", 1)[-1]]
            for sub, sub_spec in nested.get("properties", {}).items():
                out.append(f"| `{field}.{sub}` | {_schema_text(sub_spec)} | "
                           f"{' '.join(sub_spec.get('description', '').split()).replace('|', '/')} |")
    for alternatives in ("oneOf", "anyOf"):
        if alternatives in schema:
            out += ["", "One of:", ""]
            for branch in schema[alternatives]:
                parts = []
                for field, spec in branch.get("properties", {}).items():
                    if "properties" in spec:  # a params object: its names and ranges
                        inner = ", ".join(f"`{k}` {_schema_text(v)}" for k, v in spec["properties"].items())
                        parts.append(f"`{field}`: {{{inner or 'none'}}}")
                    else:
                        parts.append(f"`{field}` {_schema_text(spec)}")
                out.append(f"* {'; '.join(parts)}")
    return out


def http_reference() -> str:
    """Every operation of the OpenAPI document served for the gt-5x5 twin."""
    from fastapi.testclient import TestClient

    from digital_clay.server.app import create_app
    from digital_clay.server.service import DeviceService

    with TestClient(create_app(DeviceService.open("sim", seed=0))) as client:
        document = client.get("/api/openapi.json").json()
    schemas = document["components"]["schemas"]
    out = []
    for path, operations in document["paths"].items():
        for method, op in operations.items():
            out += ["", f"## `{method.upper()} {path}`", "", op.get("summary", ""), ""]
            params = op.get("parameters", [])
            if params:
                out += ["| parameter | in | takes | meaning |", "|---|---|---|---|"]
                out += [f"| `{q['name']}` | {q['in']} | {_schema_text(q['schema'])} | "
                        f"{q.get('description', '').replace('|', '/')} |" for q in params]
                out.append("")
            body = op.get("requestBody")
            if body:
                kinds = ", ".join(f"`{t}`" for t in body["content"])
                schema = next(iter(body["content"].values())).get("schema", {})
                if "$ref" in schema:
                    model = schema["$ref"].rsplit("/", 1)[-1]
                    out += [f"**Body** ({kinds}), `{model}`:", "", *_body_reference(model, schemas), ""]
                else:
                    out += [f"**Body** ({kinds}): {body.get('description', 'raw bytes')}", ""]
            out += ["| status | when |", "|---|---|"]
            out += [f"| {code} | {r.get('description', '').replace('|', '/')} |"
                    for code, r in sorted(op["responses"].items())]
    return "\n".join(out)


# --- the WebSocket messages ------------------------------------------------------------------

def websocket_reference() -> str:
    """Every WebSocket message and the models they carry, field by field."""
    schema = json.loads((ROOT / "python/digital_clay/server/websocket.schema.json").read_text())
    out = []
    for direction, title in (("client_to_server", "Client to server"), ("server_to_client", "Server to client")):
        out += ["", f"## {title}"]
        for name, model in schema[direction]["$defs"].items():
            out += ["", f"### `{name}`", "", " ".join(model.get("description", "").split()), "",
                    "| field | type | meaning |", "|---|---|---|"]
            for field, spec in model.get("properties", {}).items():
                kind = "`" + spec["const"] + "`" if "const" in spec else _schema_text(spec)
                if spec.get("type") == "array":
                    kind = f"array of {_schema_text(spec.get('items', {}))}"
                out.append(f"| `{field}` | {kind} | {' '.join(spec.get('description', '').split()).replace('|', '/')} |")
    return "\n".join(out)
