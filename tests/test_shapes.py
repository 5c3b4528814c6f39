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


def test_braille_text_is_centred_on_the_device_and_says_how_many_characters_fit():
    h = shapes.braille_text(5, 5, "ab", raised=0.01, low=0.002)
    # "a" (dot 1) at the top left of the first cell, "b" (dots 1, 2) in the second, 3 rows from y = 1.
    raised = {(x, y) for y in range(5) for x in range(5) if h[y, x] == 0.01}
    assert raised == {(0, 3), (3, 3), (3, 2)}, raised
    assert np.count_nonzero(h == 0.002) == 22
    with pytest.raises(ValueError, match="fits 2"):
        shapes.braille_text(5, 5, "abc")
    with pytest.raises(ValueError, match="fits 0"):
        shapes.braille_text(2, 8, "a")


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


def test_an_image_folder_is_an_animation_in_file_name_order(tmp_path):
    # Three frames, a bright bar moving left to right, saved out of order; a text file ignored.
    for k in (2, 0, 1):
        img = np.zeros((10, 30), dtype=np.uint8)
        img[:, 10 * k:10 * k + 10] = 255
        Image.fromarray(img).save(tmp_path / f"frame{k:02d}.png")
    (tmp_path / "notes.txt").write_text("not a frame")
    frames = shapes.frames_from_images(tmp_path, rows=2, cols=3, low=0.0, high=0.04)
    assert frames.shape == (3, 2, 3)
    assert [int(np.argmax(f[0])) for f in frames] == [0, 1, 2]
    assert np.allclose(frames.max(axis=(1, 2)), 0.04) and np.allclose(frames.min(axis=(1, 2)), 0.0)
    with pytest.raises(FileNotFoundError, match="does not exist"):
        shapes.frames_from_images(tmp_path / "missing", 2, 3)
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="holds no images"):
        shapes.frames_from_images(tmp_path / "empty", 2, 3)


def test_frames_are_checked_one_by_one_and_may_come_flat():
    good = np.full((2, 3, 4), 0.01)
    assert shapes.validate_frames(good.reshape(2, 12), 3, 4).shape == (2, 3, 4)
    bad = good.copy()
    bad[1, 0, 0] = np.nan
    with pytest.raises(ValueError, match="frame 1"):
        shapes.validate_frames(bad, 3, 4)
    with pytest.raises(ValueError, match=r"shape \(2, 4, 3\)"):
        shapes.validate_frames(np.full((2, 4, 3), 0.01), 3, 4)
    with pytest.raises(ValueError, match="1 to 1 frames"):
        shapes.validate_frames(good, 3, 4, max_frames=1)
    with pytest.raises(ValueError, match="must all hold 12 heights"):
        shapes.validate_frames([[0.01] * 12, [0.01] * 11], 3, 4)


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
        assert mesh.bounds[1][0] == pytest.approx(h.shape[1] * 10.0, rel=1e-6)  # mm
        # Volume: the pin cells' prisms, up to the triangulation between pin tops (mm³).
        assert mesh.volume == pytest.approx(np.sum(h + 0.002) * 1e-4 * 1e9, rel=0.15)
        back = shapes.from_mesh(path, *h.shape)  # a saved surface: its own heights, less its base
        assert np.allclose(back, h, atol=1e-6)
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


def test_stl_files_are_in_millimetres_by_default_and_say_so(tmp_path):
    h = shapes.ramp(5, 5, 0.005, 0.025)
    path = shapes.to_stl(h, pitch=0.01, path=tmp_path / "mm.stl")
    header = path.read_bytes()[:80]
    assert b"units: mm" in header and b"millimetres" in header
    mesh = trimesh.load(path)
    assert mesh.bounds[1][0] == pytest.approx(50.0, rel=1e-6)  # a 5×5 part at 10 mm pitch is 50 mm wide
    assert mesh.bounds[1][2] == pytest.approx(27.0, rel=1e-6)  # 25 mm + the 2 mm base
    assert np.allclose(shapes.from_mesh(path, 5, 5, scale_to_stroke=False), h, atol=1e-6)

    metres = shapes.to_stl(h, pitch=0.01, path=tmp_path / "m.stl", units="m")
    assert b"units: m (metres)" in metres.read_bytes()[:80]
    assert trimesh.load(metres).bounds[1][0] == pytest.approx(0.05, rel=1e-6)
    assert np.allclose(shapes.from_mesh(metres, 5, 5, scale_to_stroke=False, units="m"), h, atol=1e-6)
    assert np.allclose(shapes.from_mesh(metres, 5, 5), h, atol=1e-6)  # the header's units by default
    for bad in (lambda: shapes.to_stl(h, 0.01, tmp_path / "x.stl", units="inch"),
                lambda: shapes.from_mesh(path, 5, 5, units="cm")):
        with pytest.raises(ValueError, match="'mm', 'm'"):
            bad()


def _icon(mode="RGBA"):
    """A dark symbol on a transparent white background, as icon themes draw them."""
    img = Image.new("RGBA", (50, 50), (255, 255, 255, 0))
    img.paste((46, 52, 54, 255), (10, 10, 40, 40))
    return img if mode == "RGBA" else img.convert(mode)


def test_transparent_pixels_are_the_lowest_height(tmp_path):
    _icon().save(tmp_path / "icon.png")
    for invert in (False, True):
        h = shapes.from_image(tmp_path / "icon.png", rows=5, cols=5, low=0.0, high=0.04, invert=invert)
        border = np.concatenate([h[0], h[-1], h[:, 0], h[:, -1]])
        assert np.allclose(border, 0.0, atol=1e-9), (invert, h)  # transparent → low, whatever its colour
        assert h[2, 2] > 0.004  # the drawn symbol stands up from the field
    assert shapes.from_image(tmp_path / "icon.png", 5, 5, high=0.04, invert=True)[2, 2] == pytest.approx(
        0.04 * (1 - 51.0 / 255), abs=1e-3)  # opaque: its grey level, inverted
    # Half-transparent white is half way up; palette images with a transparent colour follow the rule too.
    Image.new("RGBA", (10, 10), (255, 255, 255, 128)).save(tmp_path / "half.png")
    assert np.allclose(shapes.from_image(tmp_path / "half.png", 2, 2, high=0.04), 0.04 * 128 / 255, atol=1e-4)
    palette = _icon().convert("P")
    palette.info["transparency"] = palette.getpixel((0, 0))
    palette.save(tmp_path / "palette.png", transparency=palette.getpixel((0, 0)))
    assert np.allclose(shapes.from_image(tmp_path / "palette.png", 5, 5, high=0.04)[0], 0.0, atol=1e-9)


def test_a_saved_surface_names_its_units_and_base_and_other_meshes_are_fitted(tmp_path):
    h = shapes.sphere_cap(5, 5, base=0.008, peak=0.040)
    path = shapes.to_stl(h, pitch=0.01, path=tmp_path / "cap.stl", base=0.003)
    assert shapes.saved_surface(path) == shapes.SavedSurface(units="mm", base=3.0)
    assert np.allclose(shapes.from_mesh(path, 5, 5), h, atol=1e-6)
    assert shapes.from_mesh(path, 5, 5, scale_to_stroke=True).max() == pytest.approx(shapes.STROKE_M)
    # The same solid written by another program: no header of ours, so fitted to the stroke.
    trimesh.load(path).export(tmp_path / "other.stl")
    assert shapes.saved_surface(tmp_path / "other.stl") is None
    assert shapes.from_mesh(tmp_path / "other.stl", 5, 5).max() == pytest.approx(shapes.STROKE_M)
