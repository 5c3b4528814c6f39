"""The public API is typed: mypy, strict, passes on the public modules (pyproject's
[tool.mypy]), and stubtest finds the extension's stubs (digital_clay/_core.pyi) true to the
built extension: every name, argument, default and kind."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def _run(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", *args], cwd=REPO, capture_output=True, text=True, timeout=600)


def test_the_public_modules_pass_mypy_strict():
    done = _run("mypy", "--no-incremental")
    assert done.returncode == 0 and "Success" in done.stdout, done.stdout[-5000:] + done.stderr[-2000:]


def test_the_extensions_stubs_match_the_built_extension():
    done = _run("mypy.stubtest", "digital_clay._core")
    assert done.returncode == 0, done.stdout[-5000:] + done.stderr[-2000:]


def test_the_package_says_it_is_typed():
    assert (REPO / "python/digital_clay/py.typed").is_file()
    assert (REPO / "python/digital_clay/_core.pyi").is_file()
