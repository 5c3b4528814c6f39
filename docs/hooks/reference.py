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
              "calibrate", "refresh_bound", "reference", "_devices", "design.models", "design.identify",
              "design.observers", "design.observer_gains", "design.feedforward", "design.device_file",
              "server.process", "server.protocol")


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

#: Units by the key's suffix (the device file names every unit in its keys).
UNIT_SUFFIXES = [("_m_per_s", "m/s"), ("_n_per_m", "N/m"), ("_n_s_per_m", "N s/m"), ("_m3_per_s", "m³/s"),
                 ("_pa_per_s", "Pa/s"), ("_m2", "m²"), ("_m3", "m³"), ("_pa", "Pa"), ("_hz", "Hz"), ("_s", "s"),
                 ("_kg", "kg"), ("_n", "N"), ("_m", "m"), ("_psi", "psi"), ("_percent", "%")]


def _unit(key: str) -> str:
    for suffix, unit in UNIT_SUFFIXES:
        if key.endswith(suffix):
            return unit
    return ""


def _device_keys(path: Path) -> dict[tuple[str, str], tuple[str, str]]:
    """(section, key) → (value, the comment before and beside it) of one device file."""
    keys: dict[tuple[str, str], tuple[str, str]] = {}
    section, comment = "", []
    for line in path.read_text().splitlines():
        stripped = line.strip()
        if stripped.startswith("#"):
            comment.append(stripped.lstrip("# "))
        elif header := re.match(r"\[\[?([^\]]+)\]\]?", stripped):
            section, comment = header.group(1), []
        elif "=" in stripped and section:
            key, _, rest = stripped.partition("=")
            value, _, beside = rest.partition(" #")
            text = " ".join([*comment, beside.strip()]).strip()
            keys.setdefault((section, key.strip()), (value.strip(), text))
            comment = []
        elif not stripped:
            comment = []
    return keys


def device_file_reference() -> str:
    """Every key of the shipped device files, by section, with its unit and each device's value."""
    files = sorted((ROOT / "devices").glob("*.toml"))
    tables = {path.stem: _device_keys(path) for path in files}
    order: list[tuple[str, str]] = []
    for table in tables.values():
        order += [k for k in table if k not in order]
    out, section = [], None
    names = list(tables)
    for sec, key in order:
        if sec != section:
            section = sec
            out += ["", f"## `[{sec}]`", "", f"| key | unit | {' | '.join(names)} | meaning |",
                    f"|---|---|{'---|' * len(names)}---|"]
        values = [tables[n].get((sec, key), ("—", ""))[0].replace("|", "\\|") for n in names]
        text = next((tables[n][(sec, key)][1] for n in names if tables[n].get((sec, key), ("", ""))[1]), "")
        out.append(f"| `{key}` | {_unit(key) or '—'} | {' | '.join(f'`{v}`' for v in values)} | "
                   f"{text.replace('|', '/')} |")
    return "\n".join(out)


# --- the HTTP API ----------------------------------------------------------------------------

def _schema_text(schema: dict) -> str:
    if "$ref" in schema:
        return f"`{schema['$ref'].rsplit('/', 1)[-1]}`"
    if "anyOf" in schema:
        return " or ".join(_schema_text(s) for s in schema["anyOf"])
    if "enum" in schema:
        return "one of " + ", ".join(f"`{v}`" for v in schema["enum"])
    text = schema.get("type", "any")
    bounds = [f"{k} {schema[k]:g}" for k in ("minimum", "exclusiveMinimum", "maximum", "exclusiveMaximum")
              if k in schema]
    return f"{text} ({', '.join(bounds)})" if bounds else str(text)


def http_reference() -> str:
    """Every operation of the OpenAPI document served for the gt-5x5 twin."""
    from fastapi.testclient import TestClient

    from digital_clay.server.app import create_app
    from digital_clay.server.service import DeviceService

    with TestClient(create_app(DeviceService.open("sim", seed=0))) as client:
        document = client.get("/api/openapi.json").json()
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
                out += [f"**Body** ({kinds}): {_schema_text(schema)}. {body.get('description', '')}".rstrip(), ""]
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
