"""Domain randomisation of the CVGL renders and the held-out style: plain renders unchanged, randomised ones
deterministic and varied with exact depth, the held-out style outside the training ranges, and ingested."""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from pipeline import ingest
from pipeline.sources.cvgl import parse_params
from pipeline.synth import appearance as ap
from pipeline.synth import cli, cvgl, render
from pipeline.synth import scene as sc
from test_renderer import depth_agrees_with_ray_caster

# sha256 of LeftRGB_000000.png of Town01 episode 0 (1 frame), seed 3, 48 px, rendered before randomisation existed
PLAIN_SHA256 = "2b9c8c0030602c28b372c92d506fbf0bc2387946eb9f3a332de118366b7f0cf5"
FILES = ("params.txt", "truth.json", "LeftRGB_000000.png", "RightRGB_000000.png", "LeftDepth_000000.npy",
         "RightDepth_000000.npy")


def files_of(folder):
    return {name: (folder / name).read_bytes() for name in FILES}


def test_plain_render_is_byte_identical_to_before(tmp_path):
    folder = cvgl.write_episode(tmp_path / "a", "Town01", 0, 1, 48, seed=3)
    assert hashlib.sha256((folder / "LeftRGB_000000.png").read_bytes()).hexdigest() == PLAIN_SHA256
    off = cvgl.write_episode(tmp_path / "b", "Town01", 0, 1, 48, seed=3, randomise=False)
    assert files_of(folder) == files_of(off)
    assert "appearance" not in json.loads((folder / "truth.json").read_text())


def test_randomised_render_is_deterministic_and_varies(tmp_path):
    a = cvgl.write_episode(tmp_path / "a", "Town01", 0, 1, 48, seed=3, randomise=True)
    b = cvgl.write_episode(tmp_path / "b", "Town01", 0, 1, 48, seed=3, randomise=True)
    assert files_of(a) == files_of(b)
    plain = cvgl.write_episode(tmp_path / "p", "Town01", 0, 1, 48, seed=3)
    # the rig's calibration is the one drawn without randomisation but for its wider FoV; the camera height moves
    pa, pp = parse_params(a / "params.txt"), parse_params(plain / "params.txt")
    assert {k: v for k, v in pa.items() if k != "fov"} == {k: v for k, v in pp.items() if k != "fov"}
    ta, tp = (json.loads((f / "truth.json").read_text()) for f in (a, plain))
    moved = ("left_height", "fov_deg")
    assert {k: v for k, v in ta["rig"].items() if k not in moved} == {k: v for k, v in tp["rig"].items() if k not in moved}
    lo, hi = ap.TRAIN_RANGES["left_height"]
    assert ta["rig"]["left_height"] == ta["appearance"]["left_height"] and lo <= ta["rig"]["left_height"] <= hi
    assert ta["frames"][0]["left_centre"][2] == pytest.approx(ta["rig"]["left_height"])
    assert not np.array_equal(cv2.imread(str(a / FILES[2])), cv2.imread(str(plain / FILES[2])))
    # another episode, another look
    c = cvgl.write_episode(tmp_path / "c", "Town01", 1, 1, 48, seed=3, randomise=True)
    tc = json.loads((c / "truth.json").read_text())
    assert tc["appearance"]["style"]["facade_colors"] != ta["appearance"]["style"]["facade_colors"]
    assert tc["appearance"]["photometric"] != ta["appearance"]["photometric"]
    mean = lambda f: cv2.imread(str(f / FILES[2])).reshape(-1, 3).mean(0)   # noqa: E731
    assert np.abs(mean(a) - mean(c)).max() > 2.0


@pytest.mark.parametrize("town", ["Town02", "Town10"])
def test_randomised_depth_matches_brute_force_ray_caster(town, tmp_path):
    """The layout jitter moves geometry: the stored depth must still be exact for the scene that truth.json
    rebuilds (scene_of), checked against the brute-force ray caster as in test_renderer."""
    size = 48
    folder = cvgl.write_episode(tmp_path, town, 2, 1, size, seed=1, randomise=True)
    truth = json.loads((folder / "truth.json").read_text())
    scene = cvgl.scene_of(truth)
    assert scene.style["lane_width"] == truth["appearance"]["style"]["lane_width"]
    K = np.array(truth["K"])
    rng = np.random.default_rng(0)
    for side in ("left", "right"):
        rot, centre = (np.array(truth["frames"][0][f"{side}_{k}"]) for k in ("rot", "centre"))
        depth = np.load(folder / f"{side.title()}Depth_000000.npy")
        assert depth_agrees_with_ray_caster(scene, K, rot, centre, depth, 80, rng) > 25


def test_training_draws_stay_in_their_ranges():
    r = ap.TRAIN_RANGES
    for e in range(40):
        town = ("Town01", "Town02", "Town03")[e % 3]
        a = ap.draw(town, np.random.default_rng([0, e, 7]), 2)
        json.dumps(a, allow_nan=False)   # JSON-safe
        st, base = a["style"], sc.TOWN_STYLES[town]
        assert r["lane_width"][0] <= st["lane_width"] <= r["lane_width"][1]
        assert r["left_height"][0] <= a["left_height"] <= r["left_height"][1]
        assert r["floor_height"][0] <= st["floor_height"] <= r["floor_height"][1]
        for key in ("sidewalk", "building_height", "window_spacing"):
            k = st[key][0] / base[key][0]
            lo, hi = r[f"{key}_scale"]
            assert lo <= k <= hi and st[key][1] == pytest.approx(base[key][1] * k)
        assert all(r["facade_saturation"][0] <= s <= r["facade_saturation"][1] for _, s, _ in a["facade_hsv"])
        assert 25 <= a["sun_elevation_deg"] <= 75 and st["sun"][2] == pytest.approx(math.sin(math.radians(
            a["sun_elevation_deg"])))
        assert st["fog_visibility"] is None or 250 <= st["fog_visibility"] <= 3000
        p = a["photometric"]
        assert 0.6 <= p["exposure"] <= 1.5 and 0 <= p["noise_sigma"] <= 5 and 0.75 <= p["gamma"] <= 1.35
        assert p["jpeg_quality"] == 0 or 35 <= p["jpeg_quality"] <= 95
        assert all(0.9 <= g <= 1.1 for side in ("Left", "Right") for g in a["sensor_gain"][side])


def test_heldout_style_lies_outside_the_training_ranges():
    train = [ap.draw(("Town01", "Town02", "Town03")[e % 3], np.random.default_rng([0, e, 7]), 1) for e in range(60)]
    held = [ap.draw("Town10", np.random.default_rng([0, e, 7]), 1) for e in range(60)]
    assert all(a["heldout"] for a in held) and not any(a["heldout"] for a in train)

    def span(draws, get):
        values = [x for a in draws for x in np.atleast_1d(get(a))]
        return min(values), max(values)

    # (value, held-out above the training range?)
    checks = {
        "camera height": (lambda a: a["left_height"], True),
        "lane width": (lambda a: a["style"]["lane_width"], True),
        "floor height": (lambda a: a["style"]["floor_height"], True),
        "facade saturation": (lambda a: [s for _, s, _ in a["facade_hsv"]], True),
        "road grey": (lambda a: np.mean(a["style"]["asphalt"]), True),
        "noise": (lambda a: a["photometric"]["noise_sigma"], True),
        "sun elevation": (lambda a: a["sun_elevation_deg"], False),
        "exposure": (lambda a: a["photometric"]["exposure"], False),
        "fog visibility": (lambda a: a["style"]["fog_visibility"] or 1e9, False),
    }
    for name, (get, above) in checks.items():
        (tlo, thi), (hlo, hhi) = span(train, get), span(held, get)
        assert (hlo > thi) if above else (hhi < tlo), (name, (tlo, thi), (hlo, hhi))
    # and outside the declared training ranges, not only the sample
    r = ap.TRAIN_RANGES
    assert span(held, checks["camera height"][0])[0] >= 2.3 > r["left_height"][1]
    assert span(held, checks["lane width"][0])[0] >= r["lane_width"][1]
    assert span(held, checks["facade saturation"][0])[0] >= 0.65 > r["facade_saturation"][1]
    assert all(a["style"]["center_double"] and not a["style"]["center_dashed"] for a in held)


def test_heldout_episodes_render_with_their_camera_height_and_ingest(tmp_path):
    folders = [Path(p) for p in cli.synth_cvgl(tmp_path / "raw", 4, 1, 48, seed=2, towns=["Town10"],
                                                 progress=False)]
    assert folders == [tmp_path / "raw" / "Town10" / f"episode_{e:04d}" for e in range(4)]
    for folder in folders:
        truth = json.loads((folder / "truth.json").read_text())
        assert truth["style"] == "industrial-dusk" and truth["appearance"]["heldout"]
        assert 2.3 <= truth["rig"]["left_height"] <= 3.0
        assert truth["frames"][0]["left_centre"][2] == pytest.approx(truth["rig"]["left_height"])
        fov = parse_params(folder / "params.txt")["fov"]
        assert cvgl.RIG_RANGES["fov_deg"][0] <= fov <= cvgl.RIG_RANGES["fov_deg"][1]
    # --randomise changes nothing for a held-out town: it is always drawn within its own ranges
    again = cli.synth_cvgl(tmp_path / "again", 1, 1, 48, seed=2, towns=["Town10"], progress=False, randomise=True)
    assert files_of(folders[0]) == files_of(Path(again[0]))
    manifest = ingest.ingest("cvgl", tmp_path / "raw", tmp_path / "shards", ingest.make_config({"size": 48}),
                             progress=False)
    assert manifest["counts"]["written"] == 4 and manifest["counts"]["rejected"] == 0
    assert manifest["d_source"] == {"depth": 4}


def test_cli_towns_and_randomise_flag(capsys):
    parser = cli.build_parser()
    args = parser.parse_args(["cvgl", "--out", "x"])
    assert args.towns == ["Town01", "Town02", "Town03"] and args.randomise == 0.0
    args = parser.parse_args(["cvgl", "--out", "x", "--towns", "Town01,Town10", "--randomise"])
    assert args.towns == ["Town01", "Town10"] and args.randomise == 1.0
    assert parser.parse_args(["cvgl", "--out", "x", "--randomise", "0.5"]).randomise == 0.5
    with pytest.raises(SystemExit):
        parser.parse_args(["cvgl", "--out", "x", "--randomise", "1.5"])
    # a share: each episode's own draw, about that share of them
    drawn = [cli.randomised(0.5, 0, e) for e in range(400)]
    assert 0.42 < np.mean(drawn) < 0.58 and drawn == [cli.randomised(0.5, 0, e) for e in range(400)]
    assert all(cli.randomised(1.0, 0, e) for e in range(50)) and not any(cli.randomised(0.0, 0, e) for e in range(50))
    with pytest.raises(SystemExit):
        parser.parse_args(["daimler", "--out", "x", "--towns", "Town10"])   # the held-out style is CVGL's only
    with pytest.raises(SystemExit):
        parser.parse_args(["cvgl", "--out", "x", "--help"])
    text = " ".join(capsys.readouterr().out.split())
    assert "Held out, never in the default: Town10=industrial-dusk" in text and "--randomise" in text
    with pytest.raises(ValueError, match="held-out"):
        sc.build_scene("Town10", 0)   # a held-out town needs its drawn style


def test_photometric_identity_is_the_plain_rendition_and_each_step_acts():
    scene = sc.build_scene("Town01", 2, x_range=(-20.0, 150.0))
    K = cvgl.intrinsics(70.0, 40)
    centre = np.array([5.0, sc.rig_lateral(scene), 1.5])
    plain, _ = render.render_view(scene, K, np.eye(3), centre, 40, 40)
    neutral = {"exposure": 1.0, "gamma": 1.0, "color_gain": [1.0, 1.0, 1.0], "noise_sigma": 0.0, "blur_sigma": 0.0,
               "vignetting": 0.0, "jpeg_quality": 0}
    same, _ = render.render_view(scene, K, np.eye(3), centre, 40, 40, photo=neutral)
    np.testing.assert_array_equal(same, plain)
    x = plain.astype(np.float32)

    def post(**change):
        return render.photometric(x, {**neutral, **change}, 1.0, np.random.default_rng(0)).astype(float)

    assert post(exposure=0.5).mean() == pytest.approx(plain.mean() * 0.5, abs=1.0)
    assert post(color_gain=[1.0, 1.0, 0.8])[..., 2].mean() < plain[..., 2].mean() - 5
    assert post(gamma=1.3).mean() < plain.mean() - 5
    vig = post(vignetting=0.3)
    assert vig[0, 0].mean() < 0.8 * plain[0, 0].mean() and np.abs(vig[20, 20] - plain[20, 20]).max() <= 1
    assert 3.5 < (post(noise_sigma=5.0) - plain).std() < 6.5
    tv = lambda im: np.abs(np.diff(im, axis=1)).mean()   # noqa: E731
    assert tv(post(blur_sigma=0.8)) < 0.8 * tv(plain.astype(float))
    jpeg = post(jpeg_quality=35)
    assert 0 < np.abs(jpeg - plain).mean() < 10


def test_fog_blends_towards_the_horizon_with_distance():
    scene = sc.build_scene("Town01", 2, x_range=(-20.0, 150.0))
    foggy = sc.build_scene("Town01", 2, x_range=(-20.0, 150.0), style={**sc.TOWN_STYLES["Town01"],
                                                                      "fog_visibility": 60.0})
    K = cvgl.intrinsics(70.0, 48)
    centre = np.array([5.0, sc.rig_lateral(scene), 1.5])
    clear, depth = render.render_view(scene, K, np.eye(3), centre, 48, 48, supersample=1)
    fog, depth_fog = render.render_view(foggy, K, np.eye(3), centre, 48, 48, supersample=1)
    np.testing.assert_array_equal(depth, depth_fog)
    horizon = np.array(sc.TOWN_STYLES["Town01"]["sky"][0], float)
    off = lambda im, m: np.abs(im[m].astype(float) - horizon).mean()   # noqa: E731
    sky = ~np.isfinite(depth)
    np.testing.assert_array_equal(fog[sky], clear[sky])   # the sky stays as is
    far = np.isfinite(depth) & (depth > 60)
    near = np.isfinite(depth) & (depth < 8)
    assert far.sum() > 20 and near.sum() > 20
    assert off(fog, far) < 0.6 * off(clear, far)          # far: mostly haze
    assert off(fog, near) > 0.75 * off(clear, near)       # near: mostly the scene


def test_randomised_episodes_vary_the_aspect_and_ingest_with_the_stretch(tmp_path):
    folders = [Path(p) for p in cli.synth_cvgl(tmp_path / "raw", 8, 1, 40, seed=4, towns=["Town01"],
                                                 progress=False, randomise=True)]
    sizes, fovs = set(), []
    for folder in folders:
        truth = json.loads((folder / "truth.json").read_text())
        image = cv2.imread(str(folder / cvgl.frame_name("LeftRGB", 0)))
        depth = np.load(folder / cvgl.frame_name("LeftDepth", 0, "npy"))
        assert image.shape[:2] == depth.shape == (truth["height"], truth["width"]) and truth["height"] == 40
        assert min(abs(truth["width"] - round(40 * a)) for a in cvgl.RANDOM_ASPECTS) == 0
        K = np.array(truth["K"])
        assert K[0, 0] == K[1, 1] and K[0, 2] == (truth["width"] - 1) / 2 and K[1, 2] == 19.5
        fov = parse_params(folder / "params.txt")["fov"]
        assert math.degrees(2 * math.atan(truth["width"] / 2 / K[0, 0])) == pytest.approx(fov, abs=1e-9)
        assert cvgl.RANDOM_FOV_DEG[0] <= fov <= cvgl.RANDOM_FOV_DEG[1]
        sizes.add(truth["width"])
        fovs.append(fov)
    assert len(sizes) > 1
    # wider than CVGL's range on both sides
    assert min(fovs) < cvgl.RIG_RANGES["fov_deg"][0] or max(fovs) > cvgl.RIG_RANGES["fov_deg"][1]
    ingest.ingest("cvgl", tmp_path / "raw", tmp_path / "shards", ingest.make_config({"size": 32, "split": {"test": 1}}),
                  progress=False)
    index = pd.concat(pd.read_parquet(p) for p in (tmp_path / "shards").glob("*.parquet") if "rejects" not in p.name)
    assert len(index) == 8 and index["orig_width"].nunique() > 1
    # stored fx / fy is the stretch of square pixels: (32 / width) / (32 / height)
    assert np.allclose(index["fx"] / index["fy"], index["orig_height"] / index["orig_width"], rtol=1e-9, atol=0)
    assert np.allclose(index[["px", "py"]], 15.5, atol=1e-9)   # the centre of the stored square
