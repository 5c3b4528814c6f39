"""The package as a user installs it: the wheel built by maturin (manylinux2014, linked by zig
against glibc 2.17), installed with pip into a fresh virtual environment outside the
repository (so that nothing of the checkout is found by accident), shows a shape on the twin,
serves the API and the page (``dclay serve`` and ``dclay demo``), and reproduces chapter 3; pip
refuses it on another Python or platform; the sdist carries what the crates embed and builds
the same wheel.

The wheel's size is written to out/test-artifacts/wheel.json.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import urllib.request
import zipfile
from pathlib import Path

import pytest

from digital_clay.server.process import ServerProcess

REPO = Path(__file__).resolve().parents[1]
ARTIFACTS = REPO / "out" / "test-artifacts"
MATURIN = Path(sys.executable).with_name("maturin")

#: What every wheel must carry besides the Python modules.
PACKAGE_DATA = ("digital_clay/_core.abi3.so", "digital_clay/server/static/index.html",
                "digital_clay/server/static/main.js", "digital_clay/server/websocket.schema.json",
                "digital_clay/server/static/api-docs/swagger-ui-bundle.js",
                "digital_clay/devices/gt-5x5.toml", "digital_clay/devices/gt-100x100.toml",
                *(f"digital_clay/teleop/scenes/{name}.xml" for name in ("soft_block", "rigid_block", "soft_sphere",
                                                                           "hinged_lid")))

#: Run by the installed package's interpreter, in a folder outside the repository.
SMOKE = """
import pathlib, sys
import numpy as np
import digital_clay
from digital_clay import Device, shapes

where = pathlib.Path(digital_clay.__file__).resolve()
assert "site-packages" in where.parts, f"digital_clay imported from {where}, not the installed wheel"
dev = Device.simulated(rows=5, cols=5, device="gt-5x5", seed=0)
target = shapes.sphere_cap(5, 5)
dev.display(target)
error = float(np.max(np.abs(dev.shape() - target)))
assert error < 1.5e-3, f"the sphere cap is shown within {error * 1e3:.2f} mm"
print("shape error mm", round(error * 1e3, 3))
# The teleoperation remote's shipped scenes load from the installed package, with MuJoCo.
from digital_clay.teleop import scene
remote = scene.load("hinged-lid", scene.Effector.of(dev.params))
assert remote.pins == 25 and float(remote.forces().max()) > 0.0
print("remote scene", remote.name)
"""


def _clean_env() -> dict:
    """This environment without the test venv's activation or paths."""
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV", "PYTHONHOME")}
    env["PATH"] = os.pathsep.join(p for p in env.get("PATH", "").split(os.pathsep) if ".venv" not in p)
    return env


def _run(args, cwd, timeout=900) -> subprocess.CompletedProcess:
    done = subprocess.run([str(a) for a in args], cwd=cwd, env=_clean_env(), capture_output=True, text=True,
                          timeout=timeout)
    assert done.returncode == 0, f"{' '.join(map(str, args))} failed:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    return done


def _wheel_in(folder: Path) -> Path:
    wheels = sorted(folder.glob("digital_clay-*.whl"))
    assert len(wheels) == 1, f"expected one wheel in {folder}, found {wheels}"
    return wheels[0]


@pytest.fixture(scope="module")
def built(tmp_path_factory):
    """The wheel and the sdist, built from this checkout as `make wheel` does."""
    if not (REPO / "python/digital_clay/server/static/index.html").is_file():
        pytest.fail("the UI is not built: run `make web` before building the wheel")
    out = tmp_path_factory.mktemp("dist")
    # As `make wheel` does: zig (from this environment, found through its python) links for glibc 2.17.
    done = subprocess.run([str(MATURIN), "build", "--release", "--zig", "--compatibility", "manylinux2014", "--out",
                           str(out)], cwd=REPO, capture_output=True, text=True, timeout=1800,
                          env={**os.environ, "PATH": f"{MATURIN.parent}{os.pathsep}{os.environ['PATH']}"})
    assert done.returncode == 0, done.stderr[-3000:]
    _run([MATURIN, "sdist", "--out", out], cwd=REPO)
    return out


@pytest.fixture(scope="module")
def installed(built, tmp_path_factory):
    """A fresh virtual environment outside the repository with only the wheel installed (and its
    dependencies from the package index)."""
    venv = tmp_path_factory.mktemp("venv")
    _run([sys.executable, "-m", "venv", venv], cwd=venv)
    _run([venv / "bin/python", "-m", "pip", "install", "--quiet", _wheel_in(built)], cwd=venv)
    return venv


def test_the_wheel_is_one_abi3_manylinux_wheel_with_the_extension_the_page_and_the_device_files(built):
    wheel = _wheel_in(built)
    assert wheel.name.endswith("-cp310-abi3-manylinux2014_x86_64.manylinux_2_17_x86_64.whl"), wheel.name
    names = set(zipfile.ZipFile(wheel).namelist())
    missing = [n for n in PACKAGE_DATA if n not in names]
    assert not missing, f"the wheel lacks {missing}"
    assert not [n for n in names if n.endswith(".map")], "source maps do not belong in the wheel"
    metadata = zipfile.ZipFile(wheel).read(next(n for n in names if n.endswith("METADATA"))).decode()
    assert "Requires-Python: >=3.10" in metadata
    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    size = wheel.stat().st_size
    (ARTIFACTS / "wheel.json").write_text(json.dumps({"wheel": wheel.name, "bytes": size}, indent=1))
    assert size < 8e6, f"the wheel is {size / 1e6:.1f} MB"


def test_the_installed_wheel_shows_a_shape_on_the_twin(installed, tmp_path):
    done = _run([installed / "bin/python", "-c", SMOKE], cwd=tmp_path)
    assert "shape error mm" in done.stdout and "remote scene hinged_lid" in done.stdout


def test_the_installed_wheel_reproduces_chapter_3(installed, tmp_path):
    _run([installed / "bin/dclay", "reproduce", "ch3", "--quick", "--quiet", "--out", tmp_path / "ch3"], cwd=tmp_path)
    report = (tmp_path / "ch3" / "report.md").read_text()
    assert "velocity" in report.lower()
    assert list((tmp_path / "ch3").glob("*.png")), "the report's plots are missing"


@pytest.mark.parametrize("command", ["serve", "demo"])
def test_the_installed_wheel_serves_the_api_and_the_page(installed, tmp_path, command):
    with ServerProcess(command=(str(installed / "bin/dclay"), command), cwd=str(tmp_path)) as served:
        with urllib.request.urlopen(served.url.rstrip("/") + "/api/state", timeout=30) as answer:
            state = json.loads(answer.read())
        assert state["device"]["rows"] == 5 and state["device"]["cols"] == 5
        with urllib.request.urlopen(served.url, timeout=30) as answer:
            page = answer.read().decode()
        assert "main.js" in page
        with urllib.request.urlopen(served.url.rstrip("/") + "/main.js", timeout=30) as answer:
            assert len(answer.read()) > 100_000
        with urllib.request.urlopen(served.url.rstrip("/") + "/docs", timeout=30) as answer:
            assert "swagger-ui-bundle.js" in answer.read().decode()
    assert served.proc.returncode == 0, served.output


def test_the_sdist_carries_every_file_the_crates_embed(built):
    """A build from the sdist alone reads what ``include_str!``/``include_bytes!`` name (the
    build below reuses this checkout's compiled crates, so it would not notice one missing)."""
    import re
    import tarfile

    (sdist,) = built.glob("digital_clay-*.tar.gz")
    with tarfile.open(sdist) as archive:
        names = {n.split("/", 1)[1] for n in archive.getnames() if "/" in n}
    wanted = []
    for source in (REPO / "crates").rglob("*.rs"):
        for target in re.findall(r'include_(?:str|bytes)!\("([^"]+)"\)', source.read_text()):
            wanted.append((source.parent / target).resolve().relative_to(REPO).as_posix())
    assert wanted, "no embedded file found: the search is wrong"
    missing = [w for w in wanted if w not in names]
    assert not missing, f"the sdist lacks {missing}"


def test_the_sdist_builds_the_same_wheel(built, tmp_path):
    sdists = sorted(built.glob("digital_clay-*.tar.gz"))
    assert len(sdists) == 1, sdists
    env_target = {"CARGO_TARGET_DIR": str(REPO / "target")}  # the dependencies are compiled already
    done = subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "--quiet",
                           "-w", tmp_path, sdists[0]], cwd=tmp_path, env={**_clean_env(), **env_target,
                                                                         "PATH": f"{MATURIN.parent}{os.pathsep}"
                                                                                 f"{os.environ['PATH']}"},
                          capture_output=True, text=True, timeout=900)
    assert done.returncode == 0, done.stderr[-3000:]
    from_sdist = set(zipfile.ZipFile(_wheel_in(tmp_path)).namelist())
    from_tree = set(zipfile.ZipFile(_wheel_in(built)).namelist())
    assert from_sdist == from_tree, f"only from the tree: {from_tree - from_sdist}; only from the sdist: " \
                                    f"{from_sdist - from_tree}"


@pytest.mark.parametrize("target, supported", [
    (("--python-version", "3.10", "--platform", "manylinux2014_x86_64"), True),
    (("--python-version", "3.13", "--platform", "manylinux2014_x86_64"), True),
    (("--python-version", "3.9", "--platform", "manylinux_2_34_x86_64"), False),
    (("--python-version", "3.12", "--platform", "manylinux2010_x86_64"), False),
    (("--python-version", "3.12", "--platform", "musllinux_1_2_x86_64"), False),
    (("--python-version", "3.12", "--platform", "manylinux2014_aarch64"), False),
    (("--python-version", "3.12", "--platform", "macosx_11_0_arm64"), False),
    (("--python-version", "3.12", "--platform", "win_amd64"), False),
])
def test_pip_refuses_the_wheel_at_install_time_on_an_unsupported_python_or_platform(built, tmp_path, target, supported):
    done = subprocess.run([sys.executable, "-m", "pip", "install", "--dry-run", "--no-deps", "--only-binary=:all:",
                           "--target", tmp_path / "t", *target, _wheel_in(built)], capture_output=True, text=True,
                          timeout=120)
    if supported:
        assert done.returncode == 0, done.stderr
    else:
        assert done.returncode != 0 and "is not a supported wheel on this platform" in done.stderr, done.stderr
