"""The renderer: exact depth against a brute-force ray caster, determinism, layout, towns."""

import json
import math

import cv2
import numpy as np
import pytest

from pipeline.synth import cvgl, render
from pipeline.synth import scene as sc
from pipeline.sources.cvgl import parse_params

A = np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]], np.float64)


def ray_through(K, world_from_flu, u, v):
    """World direction of the ray through pixel (u, v), by hand (independent of model/camera.py)."""
    d_opt = np.linalg.solve(K, [u, v, 1.0])
    return world_from_flu @ A.T @ d_opt, d_opt


def depth_agrees_with_ray_caster(scene, K, rot, centre, depth, samples, rng) -> int:
    """Assert the rasteriser's face ids and depth (H,W) at `samples` random pixels off edges equal the
    brute-force ray caster's (Scene.intersect); returns how many pixels were checked."""
    height, width = depth.shape
    (ids, _), = render.rasterize(scene, K, rot, centre, height, width)
    checked = 0
    for u, v in zip(rng.integers(1, width - 1, samples), rng.integers(1, height - 1, samples)):
        if len(np.unique(ids[v - 1:v + 2, u - 1:u + 2])) > 1:
            continue  # on an edge the rasteriser's coverage rule decides, not the geometry
        direction, d_opt = ray_through(K, rot, u, v)
        dist, face = scene.intersect(centre, direction)
        expected = dist / np.linalg.norm(direction)   # depth along the optical axis (d_opt has z = 1)
        assert face == ids[v, u]
        if math.isinf(expected):
            assert math.isinf(depth[v, u])
        else:
            assert depth[v, u] == pytest.approx(expected, rel=1e-5)
        checked += 1
    return checked


@pytest.mark.parametrize("town", list(sc.TOWN_STYLES))
def test_depth_matches_brute_force_ray_caster(town):
    scene = sc.build_scene(town, 5, x_range=(-20.0, 150.0))
    size = 64
    K = cvgl.intrinsics(75.0, size)
    rot = np.eye(3)
    centre = np.array([12.0, sc.rig_lateral(scene), 1.6])
    rgb, depth = render.render_view(scene, K, rot, centre, size, size)
    assert depth_agrees_with_ray_caster(scene, K, rot, centre, depth, 100, np.random.default_rng(0)) > 30


def test_rendering_is_deterministic_and_towns_differ(tmp_path):
    a = cvgl.write_episode(tmp_path / "a", "Town01", 0, 1, 48, seed=3)
    b = cvgl.write_episode(tmp_path / "b", "Town01", 0, 1, 48, seed=3)
    c = cvgl.write_episode(tmp_path / "c", "Town03", 0, 1, 48, seed=3)
    name = cvgl.frame_name("LeftRGB", 0)
    assert (a / name).read_bytes() == (b / name).read_bytes()
    assert not np.array_equal(cv2.imread(str(a / name)), cv2.imread(str(c / name)))


def test_episode_layout_and_ranges(tmp_path):
    folder = cvgl.write_episode(tmp_path, "Town02", 3, 2, 40, seed=1)
    assert folder == tmp_path / "Town02" / "episode_0003"
    for f in range(2):
        for kind, ext in (("LeftRGB", "png"), ("RightRGB", "png"), ("LeftDepth", "npy"), ("RightDepth", "npy")):
            assert (folder / cvgl.frame_name(kind, f, ext)).exists()
        img = cv2.imread(str(folder / cvgl.frame_name("LeftRGB", f)), cv2.IMREAD_UNCHANGED)
        assert img.shape == (40, 40, 3) and img.dtype == np.uint8
        depth = np.load(folder / cvgl.frame_name("RightDepth", f, "npy"))
        assert depth.dtype == np.float32 and depth.shape == (40, 40) and np.isfinite(depth).any()
    params = parse_params(folder / "params.txt")
    lo, hi = cvgl.RIG_RANGES["fov_deg"]
    assert lo <= params["fov"] <= hi and 0.2 <= params["y"] <= 0.7 and -30 <= params["pitch"] <= 30
    truth = json.loads((folder / "truth.json").read_text())
    assert truth["params"] == params and truth["town"] == "Town02" and truth["style"] == "avenue"
    # the rig moves along the street between frames
    c0, c1 = (np.array(truth["frames"][i]["left_centre"]) for i in range(2))
    assert np.linalg.norm(c1 - c0) > 1.0


def test_supersampling_antialiases_edges():
    scene = sc.build_scene("Town01", 2, x_range=(-20.0, 150.0))
    K = cvgl.intrinsics(70.0, 64)
    centre = np.array([5.0, sc.rig_lateral(scene), 1.5])
    aliased, _ = render.render_view(scene, K, np.eye(3), centre, 64, 64, supersample=1)
    smooth, depth = render.render_view(scene, K, np.eye(3), centre, 64, 64, supersample=2)
    _, depth1 = render.render_view(scene, K, np.eye(3), centre, 64, 64, supersample=1)
    np.testing.assert_array_equal(depth, depth1)  # depth is always sampled at the pixel centres
    tv = lambda im: np.abs(np.diff(im.astype(float), axis=1)).mean()
    assert tv(smooth) < tv(aliased)


def test_an_interrupted_render_leaves_no_partial_file_under_a_final_name(tmp_path, monkeypatch):
    """Every file the renderer writes goes through a temporary name and a rename (write_atomic, durable=False:
    one os.sync at the command's end): stopped in the middle of a file, nothing stands under that file's name
    and no temporary file is left; the files before it are whole (on main a stop left a partial PNG)."""
    from pipeline.shards import writer
    from pipeline.synth import cvgl
    full = cvgl.write_episode(tmp_path / "full", "Town01", 0, 2, 48, 3)
    calls = {"n": 0}
    real_write = writer.os.replace

    def stop_at_the_fourth(src, dst):
        calls["n"] += 1
        if calls["n"] == 4:
            raise KeyboardInterrupt
        return real_write(src, dst)
    monkeypatch.setattr(writer.os, "replace", stop_at_the_fourth)
    with pytest.raises(KeyboardInterrupt):
        cvgl.write_episode(tmp_path / "cut", "Town01", 0, 2, 48, 3)
    cut = tmp_path / "cut" / full.relative_to(tmp_path / "full")
    names = sorted(p.name for p in cut.iterdir())
    assert len(names) == 3 and not [n for n in names if "tmp" in n], names
    assert all((cut / n).read_bytes() == (full / n).read_bytes() for n in names)
