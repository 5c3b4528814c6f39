"""The documentation site builds as `make docs` builds it, with no warning (MkDocs strict:
broken links and anchors fail), every reference page generated, and the crates' rustdoc under
rust/; a public item without a docstring fails the build and is named."""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
MKDOCS = Path(sys.executable).with_name("mkdocs")


def _hooks():
    spec = importlib.util.spec_from_file_location("docs_reference_hooks", REPO / "docs/hooks/reference.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_site_builds_without_a_warning_with_every_reference_and_the_rustdoc(tmp_path):
    env = {**os.environ, "RUSTDOCFLAGS": "-D warnings", "NO_MKDOCS_2_WARNING": "1"}
    rust = subprocess.run(["cargo", "doc", "--no-deps", "--workspace", "--release"], cwd=REPO, env=env,
                          capture_output=True, text=True, timeout=900)
    assert rust.returncode == 0, rust.stderr[-3000:]
    site = tmp_path / "site"
    built = subprocess.run([str(MKDOCS), "build", "--strict", "--site-dir", str(site)], cwd=REPO, env=env,
                           capture_output=True, text=True, timeout=600)
    assert built.returncode == 0, built.stderr[-3000:]
    pages = sorted(p.relative_to(site).as_posix() for p in site.glob("**/*.html") if not p.is_relative_to(site / "rust"))
    (REPO / "out" / "test-artifacts").mkdir(parents=True, exist_ok=True)
    (REPO / "out" / "test-artifacts" / "docs-pages.txt").write_text("\n".join(pages) + "\n")
    cli = (site / "reference/cli.html").read_text()
    assert "dclay serve" in cli and "--record-limit" in cli
    assert "damper_air_volume_m3" in (site / "reference/device-file.html").read_text()
    http = (site / "reference/http.html").read_text()
    assert "/api/shape/primitive" in http and "maximum 4" in http
    assert "SubscribeMessage" in (site / "reference/websocket-messages.html").read_text()
    python = (site / "reference/python.html").read_text()
    assert "simulated" in python and ":class:`" not in python  # roles shown as code
    assert (site / "rust/clay_core/index.html").is_file() and (site / "rust/_core/index.html").is_file()


def test_an_undocumented_public_item_is_named(tmp_path):
    package = tmp_path / "pkg"
    package.mkdir()
    (package / "__init__.py").write_text('"""A package."""\n')
    (package / "things.py").write_text('"""Things."""\n\n\ndef documented():\n    """Yes."""\n\n\n'
                                       'def bare():\n    pass\n\n\nclass Box:\n    """A box."""\n\n'
                                       '    def open(self):\n        pass\n\n    def _private(self):\n        pass\n')
    missing = _hooks().undocumented("pkg", tmp_path, ("things",))
    assert missing == ["pkg.things.bare", "pkg.things.Box.open"]
    assert _hooks().undocumented() == [], "the package's own public items all have docstrings"
