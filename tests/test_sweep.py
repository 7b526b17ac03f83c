"""The rotation sweep (model/sweep.py): its warps against grid_sample and OpenCV, its peak at the true (fy, θ)."""

import math

import cv2
import numpy as np
import pytest
import torch
from skimage import data

from model.network import build_model
from model.parameters import PARAMS
from model.sweep import SWEEP_DEFAULTS, RotationSweep, bilinear_matrix, cell_indicator


def texture(size: int) -> np.ndarray:
    """A real photograph (scikit-image's Motorcycle), area-resized to a square: texture of every scale."""
    img = data.stereo_motorcycle()[0][:, 120:620]
    return cv2.resize(img, (size, size), interpolation=cv2.INTER_AREA)


def pitched_view(img: np.ndarray, f: float, pitch_deg: float) -> np.ndarray:
    """What a camera of the same K pitched by `pitch_deg` (positive down) sees of a far scene, by OpenCV alone:
    x_right = K R K^-1 x_left with R the rotation about the optical x axis (cv2.Rodrigues)."""
    s = img.shape[0]
    K = np.array([[f, 0, (s - 1) / 2], [0, f, (s - 1) / 2], [0, 0, 1.0]])
    # looking down by θ: a point ahead, (0, 0, 1) in the left optical frame, is at (0, -sin θ, cos θ) in the
    # pitched one (above its axis): R = Rx(θ)
    R, _ = cv2.Rodrigues(np.array([math.radians(pitch_deg), 0.0, 0.0]))
    G = K @ R @ np.linalg.inv(K)
    return cv2.warpPerspective(img, G, (s, s), flags=cv2.INTER_LINEAR)


def as_batch(*images):
    return [torch.from_numpy(i).permute(2, 0, 1)[None].float() / 255 for i in images]


def test_bilinear_matrix_is_grid_sample():
    torch.manual_seed(0)
    size = 12
    grid = torch.rand(3, size, size, 2) * 2.4 - 1.2
    valid = (torch.rand(3, size, size) > 0.2).float()
    image = torch.rand(size, size)
    expected = torch.nn.functional.grid_sample(image.expand(3, 1, size, size), grid, mode="bilinear",
                                               padding_mode="zeros", align_corners=False)[:, 0] * valid
    got = (bilinear_matrix(grid, valid, size) @ image.reshape(-1)).view(3, size, size)
    assert torch.allclose(got, expected, atol=1e-6)


def test_cells_partition_the_image():
    cells = cell_indicator(32, 2)
    assert cells.sum(0).tolist() == [256.0] * 4 and (cells.sum(1) == 1).all()
    assert cells[0, 0] == 1 and cells[31, 1] == 1 and cells[32 * 31, 2] == 1 and cells[-1, 3] == 1


@pytest.mark.parametrize("focal_step,pitch_deg", [(3, 10.0), (6, -13.333333333333334), (8, 20.0)])
def test_score_peaks_at_the_true_focal_length_and_pitch(focal_step, pitch_deg):
    sweep = RotationSweep()
    size = sweep.size
    lo, hi = SWEEP_DEFAULTS["focal_range"]
    ratios = np.logspace(math.log10(lo), math.log10(hi), SWEEP_DEFAULTS["focal_steps"])
    pitches = np.linspace(*SWEEP_DEFAULTS["pitch_range_deg"], SWEEP_DEFAULTS["pitch_steps"])
    f = ratios[focal_step] * size
    img = texture(size * 4)
    # rendered at 4x and area-resized, as a camera of 4x the pixels would, then matched at the sweep's size
    right = pitched_view(img, f * 4, pitch_deg)
    left, right = as_batch(img, right)
    score = sweep.scores(left, right)[0].mean(0)
    i, j = np.unravel_index(score.argmax().item(), score.shape)
    assert (i, j) == (focal_step, int(np.argmin(np.abs(pitches - pitch_deg))))
    assert score.max() > 3 * score.abs().median()   # a peak, not a plateau


def test_an_unpitched_pair_says_nothing_about_the_focal_length():
    sweep = RotationSweep()
    img = texture(sweep.size)
    score = sweep.scores(*as_batch(img, img))[0].mean(0)
    zero = SWEEP_DEFAULTS["pitch_steps"] // 2
    assert torch.allclose(score[:, zero], torch.ones(SWEEP_DEFAULTS["focal_steps"]), atol=1e-4)
    assert (score.argmax(1) == zero).all()


def test_shapes_are_checked():
    with pytest.raises(ValueError, match=r"\(2, 1, 32, 32\)"):
        RotationSweep().scores(torch.zeros(2, 1, 32, 32), torch.zeros(2, 1, 32, 32))
    with pytest.raises(ValueError, match="unknown sweep key"):
        RotationSweep(cell=3)


def stats():
    return {p: {"mean": 1.0, "std": 1.0} for p in PARAMS}


def test_the_sweep_is_on_where_the_pitch_is_relative():
    assert build_model({"derotate": True}, stats()).architecture["sweep"] is True
    assert build_model({"derotate": False}, stats()).architecture["sweep"] is False
    assert build_model({"derotate": True, "sweep": False}, stats()).net.sweep is None
    model = build_model({"derotate": True}, stats())
    out = model({"left": torch.rand(2, 3, 48, 48), "right": torch.rand(2, 3, 48, 48)})
    assert out["params"].shape == (2, 10)
    with pytest.raises(ValueError, match="sweep"):
        build_model({"model": "deepfocal", "sweep": True}, stats())
