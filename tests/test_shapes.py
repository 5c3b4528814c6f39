"""Shapes: primitives, images and meshes in, a closed STL solid out."""

import numpy as np
import pytest
import trimesh
from PIL import Image

from digital_clay import shapes

PRIMITIVES = [
    lambda: shapes.plane(5, 5, 0.02), lambda: shapes.ramp(5, 5), lambda: shapes.ramp(4, 6, axis="y"),
    lambda: shapes.sphere_cap(5, 5), lambda: shapes.saddle(5, 5), lambda: shapes.wave(6, 9),
    lambda: shapes.checkerboard(5, 5), lambda: shapes.random(5, 5, seed=3), lambda: shapes.sphere_cap(100, 100),
]


@pytest.mark.parametrize("make", PRIMITIVES)
def test_primitives_are_valid_height_maps(make):
    h = make()
    assert h.ndim == 2 and np.all(np.isfinite(h))
    assert h.min() >= 0 and h.max() <= shapes.STROKE_M


def test_primitive_geometry():
    cap = shapes.sphere_cap(5, 5, base=0.01, peak=0.04)
    assert cap[2, 2] == pytest.approx(0.04) and cap[0, 0] == pytest.approx(0.01)
    assert np.allclose(cap, cap.T) and np.allclose(cap, cap[::-1])
    r = shapes.ramp(3, 5, 0.0, 0.04)
    assert np.allclose(r[:, 0], 0) and np.allclose(r[:, -1], 0.04)
    c = shapes.checkerboard(2, 2, 0.01, 0.03)
    assert c[0, 0] == 0.03 and c[0, 1] == 0.01
    s = shapes.saddle(5, 5)
    assert s[2, 0] > s[2, 2] > s[0, 2]


def test_braille_spells_cells():
    b = shapes.braille("ab", raised=0.01)
    assert b.shape == (3, 5)
    top = b[::-1]  # first row of the cells at the top
    assert top[0, 0] == 0.01 and top[1, 0] == 0 and top[1, 3] == 0.01  # a: dot 1; b: dots 1, 2
    with pytest.raises(ValueError, match="a-z"):
        shapes.braille("7")


@pytest.mark.parametrize("heights, words", [
    (np.zeros(5), "2-D"),
    (np.full((2, 2), np.nan), "NaN"),
    (np.full((2, 2), 0.1), "[0, 0.048]"),
    (np.full((2, 2), -0.01), "[0, 0.048]"),
])
def test_validate_names_the_problem(heights, words):
    with pytest.raises(ValueError) as err:
        shapes.validate(heights)
    assert words in str(err.value)
    with pytest.raises(ValueError, match=r"shape \(5, 5\)"):
        shapes.validate(np.zeros((4, 5)), rows=5, cols=5)
    assert shapes.validate(np.full((2, 2), 0.1), clip=True).max() == shapes.STROKE_M


def test_from_image(tmp_path):
    grad = np.tile(np.linspace(0, 255, 50).astype(np.uint8), (40, 1))
    grad[:20] = 255  # top half white
    Image.fromarray(grad).save(tmp_path / "g.png")
    h = shapes.from_image(tmp_path / "g.png", rows=4, cols=5, low=0.0, high=0.04)
    assert h.shape == (4, 5)
    assert np.allclose(h[2:], 0.04, atol=1e-3)  # image top → largest y
    assert np.all(np.diff(h[0]) > 0)  # the gradient left to right
    inv = shapes.from_image(tmp_path / "g.png", rows=4, cols=5, low=0.0, high=0.04, invert=True)
    assert np.allclose(h + inv, 0.04, atol=1e-9)
    (tmp_path / "bad.png").write_bytes(b"no image")
    with pytest.raises(ValueError, match="not an image"):
        shapes.from_image(tmp_path / "bad.png", 4, 4)
    with pytest.raises(FileNotFoundError):
        shapes.from_image(tmp_path / "missing.png", 4, 4)


def test_stl_is_a_closed_solid_and_reads_back(tmp_path):
    for h in (shapes.sphere_cap(5, 5), shapes.checkerboard(5, 5), shapes.saddle(3, 8), shapes.plane(1, 1)):
        path = shapes.to_stl(h, pitch=0.01, path=tmp_path / "s.stl", base=0.002)
        mesh = trimesh.load(path)
        assert mesh.is_watertight and mesh.is_winding_consistent and mesh.volume > 0
        assert mesh.bounds[1][0] == pytest.approx(h.shape[1] * 0.01, rel=1e-6)
        # Volume: the pin cells' prisms, up to the triangulation between pin tops.
        assert mesh.volume == pytest.approx(np.sum(h + 0.002) * 1e-4, rel=0.15)
        back = shapes.from_mesh(path, *h.shape, scale_to_stroke=False)
        assert np.allclose(back - 0.002, h, atol=1e-6)
    with pytest.raises(ValueError, match="pitch"):
        shapes.to_stl(h, pitch=-1, path=tmp_path / "x.stl")


def test_from_mesh_casts_the_top_surface(tmp_path):
    sphere = trimesh.creation.icosphere(subdivisions=4, radius=0.02)
    sphere.export(tmp_path / "sphere.obj")
    h = shapes.from_mesh(tmp_path / "sphere.obj", 9, 9)
    assert h.max() == pytest.approx(shapes.STROKE_M)
    assert h[4, 4] == h.max() and h[4, 0] < h[4, 4]
    # Compare with the analytic top of the sphere at the pin centres.
    xs = -0.02 + (np.arange(9) + 0.5) / 9 * 0.04
    gx, gy = np.meshgrid(xs, xs)
    expected = np.sqrt(np.clip(0.02**2 - gx**2 - gy**2, 0, None)) + 0.02
    expected *= shapes.STROKE_M / expected.max()
    inside = gx**2 + gy**2 < (0.018) ** 2
    assert np.allclose(h[inside], expected[inside], atol=1.5e-3)
    (tmp_path / "junk.stl").write_text("solid nothing\nendsolid\n")
    with pytest.raises(ValueError):
        shapes.from_mesh(tmp_path / "junk.stl", 5, 5)
