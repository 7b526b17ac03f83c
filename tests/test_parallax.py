"""The parallax branch: block matching recovers known shifts, and derotating a rendered pair with its true
K and pitch leaves only the parallax of its translation (none for a pure rotation)."""

import json

import cv2
import numpy as np
import pytest
import torch

from model import camera
from model.losses import build_loss
from model.network import PARAMS, build_model
from model.parallax import ParallaxBranch, block_match, box_mean, grey
from pipeline.synth import cvgl

SIZE = 64


def texture(h=48, w=56, seed=0):
    rng = np.random.default_rng(seed)
    return torch.from_numpy(cv2.GaussianBlur(rng.uniform(0, 1, (h, w)).astype(np.float32), (3, 3), 0.8))[None, None]


@pytest.mark.parametrize("du,dv", [(0, 0), (3, -2), (-4, 1)])
def test_block_match_recovers_a_known_shift(du, dv):
    left = texture()
    right = torch.roll(left, (dv, du), (2, 3))            # left(u, v) == right(u + du, v + dv)
    flow = block_match(left, right, radius=5, temperature=0.02)    # sharper than the default: near-exact
    core = flow[0, :, 8:-8, 8:-8]
    assert flow.shape == (1, 3, 48, 56)
    for got, want in ((core[0], du), (core[1], dv)):
        err = (got - want).abs()
        assert err.median() < 0.01 and err.quantile(0.95) < 0.1, (err.median(), err.quantile(0.95))
    assert core[2].median() > 0.9                       # a confident peak on texture


def test_block_match_is_not_confident_on_a_flat_image():
    flat = torch.full((1, 1, 20, 20), 0.5)
    assert block_match(flat, flat, radius=3)[0, 2].max() < 0.1


def test_block_match_and_grey_check_shapes():
    with pytest.raises(ValueError, match=r"\(1, 3, 8, 8\)"):
        block_match(torch.zeros(1, 3, 8, 8), torch.zeros(1, 3, 8, 8), 2)
    with pytest.raises(ValueError, match=r"\(1, 1, 8, 8\)"):
        grey(torch.zeros(1, 1, 8, 8))


def rendered_pair(tmp_path, overrides):
    folder = cvgl.write_episode(tmp_path, "Town01", 0, 1, SIZE, seed=4, overrides=overrides)
    truth = json.loads((folder / "truth.json").read_text())
    load = lambda name: torch.from_numpy(cv2.imread(str(folder / name))[..., ::-1].copy()).permute(2, 0, 1)[None] / 255.0
    K = torch.tensor(truth["K"], dtype=torch.float32)[None]
    carla = truth["params"]
    _, pitch = camera.carla_to_world(torch.tensor([[carla["x"], carla["y"], carla["z"]]]), torch.tensor([carla["pitch"]]))
    return load("LeftRGB_000000.png"), load("RightRGB_000000.png"), K, pitch


def displacement(left, right, K, pitch, derotate):
    field = ParallaxBranch(derotate).displacement(left, right, K, pitch)
    radius = round(0.1 * SIZE)
    keep = (field[0, 2] > 0.5) & (field[0, 3] > 0.99)   # confident, and inside the derotated right image
    return field[0, 0][keep] * radius, field[0, 1][keep] * radius


def test_derotation_with_the_true_pitch_leaves_no_displacement_for_a_pure_rotation(tmp_path):
    left, right, K, pitch = rendered_pair(tmp_path, {"right_x": 0.0, "right_y": 0.0, "right_z": 0.0,
                                                     "right_pitch_deg": 12.0})
    du, dv = displacement(left, right, K, pitch, derotate=True)
    assert du.numel() > 0.1 * SIZE * SIZE
    assert du.abs().median() < 0.3 and dv.abs().median() < 0.3, (du.abs().median(), dv.abs().median())
    # without the derotation the 12-degree pitch is a large vertical displacement (beyond the search window)
    _, dv_raw = displacement(left, right, K, pitch, derotate=False)
    assert dv_raw.abs().median() > 3


def test_a_lateral_offset_leaves_parallax_that_grows_toward_the_road(tmp_path):
    """Right camera 0.6 m to the right, pitched 10 degrees: after derotation the scene moves left in the right
    image (du < 0), most on the near road at the bottom of the image."""
    left, right, K, pitch = rendered_pair(tmp_path, {"right_x": 0.0, "right_y": 0.6, "right_z": 0.0,
                                                     "right_pitch_deg": -10.0, "left_pitch_deg": 6.0})
    field = ParallaxBranch(True).displacement(left, right, K, pitch)[0]
    du = field[0] * round(0.1 * SIZE)
    keep = (field[2] > 0.5) & (field[3] > 0.99)
    rows = torch.arange(SIZE).view(-1, 1).expand(SIZE, SIZE)
    bottom, top = du[keep & (rows >= 48)], du[keep & (rows < 24)]
    assert bottom.numel() > 50 and top.numel() > 50
    assert bottom.median() < -1.0 and bottom.median() < top.median() - 0.5, (bottom.median(), top.median())


def test_parallax_model_routes_translation_through_the_branch():
    stats = {p: {"mean": 1.0, "std": 2.0} for p in PARAMS}
    model = build_model({"fusion": "parallax"}, stats)
    batch = {"left": torch.rand(2, 3, 48, 48), "right": torch.rand(2, 3, 48, 48)}
    out = model(batch)
    assert out["params"].shape == (2, 10) and out["rotation"].shape == (2, 3, 3)
    # b depends on the parallax features; fx does not (it feeds the derotation, detached)
    for name, expect in (("b", True), ("fx", False)):
        model.zero_grad()
        model(batch)["params"][:, PARAMS.index(name)].sum().backward()
        grad = sum(p.grad.abs().sum() for p in model.net.parallax.body.parameters() if p.grad is not None)
        assert (grad > 0) == expect, name
    with pytest.raises(ValueError, match="fusion"):
        build_model({"fusion": "early"}, stats)
    with pytest.raises(ValueError, match="two-tower"):
        build_model({"model": "deephomo", "fusion": "parallax"}, stats)


def planes_seen_by_a_rectified_rig(n: int, rng: np.random.Generator, size: int = 32) -> dict:
    """n pairs of a textured fronto-parallel plane at a fixed depth, seen by a rectified rig whose baseline b
    varies (0.2 to 0.8 m): the right view is the left shifted by the disparity d = 4 b px (fx b / depth), so
    b is in the parallax only; every other label is constant."""
    b = rng.uniform(0.2, 0.8, n)
    left, right = np.empty((2, n, size, size, 3), np.float32)
    for i in range(n):
        texture = cv2.GaussianBlur(rng.uniform(0, 1, (size + 16, size + 16, 3)).astype(np.float32), (0, 0), 1.0)
        left[i] = texture[8:8 + size, 8:8 + size]
        shift = np.float32([[1, 0, 8 + 4.0 * b[i]], [0, 1, 8]])          # right(u, v) = left(u + d, v)
        right[i] = cv2.warpAffine(texture, shift, (size, size), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    params = np.tile([40.0, 40.0, (size - 1) / 2, (size - 1) / 2, 0.0, 10.0, 0.0, 0.0, 0.0, 0.0], (n, 1))
    params[:, PARAMS.index("b")] = b
    params[:, PARAMS.index("ty")] = -b                                    # the right camera b to the right
    images = lambda a: torch.from_numpy(a).permute(0, 3, 1, 2).contiguous()
    return {"left": images(left), "right": images(right), "params": torch.from_numpy(params).float()}


def refresh_batch_norm(model, data: dict, batch: int = 64) -> None:
    """Running BatchNorm statistics recomputed on the training images: after 32 steps at momentum 0.1 they lag
    behind the weights (held-out b error 0.054 m with them, 0.027 m refreshed), as they would not in a longer run."""
    norms = [m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)]
    for m in norms:
        m.reset_running_stats()
        m.momentum = None                                                 # a plain mean over the passes
    model.train()
    with torch.no_grad():
        for s in range(0, len(data["params"]), batch):
            model({k: v[s:s + batch] for k, v in data.items()})
    for m in norms:
        m.momentum = 0.1
    model.eval()


def test_parallax_model_learns_b_on_a_small_set():
    """CI-sized (the slow test of tests/test_train.py does it at the demo's budget): the parallax model, trained
    with the baseline loss for 32 steps on 256 pairs, predicts the held-out b with well under half the error of
    the constant predictor (the training mean). Measured: 0.16 to 0.20 of it over seeds 0-3; with b dropped
    from the loss or the parallax input zeroed, 1.01."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)                  # tiny tensors: a second thread only waits on a busy machine
    try:
        torch.manual_seed(0)
        rng = np.random.default_rng(0)
        train, held_out = planes_seen_by_a_rectified_rig(256, rng), planes_seen_by_a_rectified_rig(64, rng)
        stats = {p: {"mean": float(train["params"][:, i].mean()), "std": float(train["params"][:, i].std())}
                 for i, p in enumerate(PARAMS)}
        model = build_model({"fusion": "parallax", "derotate": False}, stats)   # rectified: nothing to derotate
        loss = build_loss({"loss": "baseline"}, model.scaler, stats)
        steps, batch = 32, 32
        optimiser = torch.optim.Adam(model.parameters(), lr=3e-3)
        schedule = torch.optim.lr_scheduler.LambdaLR(optimiser, lambda k: 1 - k / steps)
        model.train()
        for step in range(steps):
            if step % (256 // batch) == 0:
                order = torch.randperm(256)
            pick = order[step % (256 // batch) * batch:][:batch]
            optimiser.zero_grad()
            losses, _ = loss(model({k: v[pick] for k, v in train.items()}), {"params": train["params"][pick]})
            losses["total"].mean().backward()
            optimiser.step()
            schedule.step()
        refresh_batch_norm(model, train)
        with torch.no_grad():
            b_pred = model.scaler.physical(model(held_out)["params"])[:, PARAMS.index("b")]
    finally:
        torch.set_num_threads(threads)
    b_true = held_out["params"][:, PARAMS.index("b")]
    error = (b_pred - b_true).abs().mean().item()
    constant = (b_true - stats["b"]["mean"]).abs().mean().item()
    print(f"\nheld-out b MAE {error:.4f} m, the constant predictor's {constant:.4f} m ({error / constant:.2f})")
    assert error < 0.4 * constant, (error, constant)


def test_box_mean_is_opencvs_box_filter():
    """box_mean (block matching's patch mean) against cv2.blur on the valid interior, for odd and even patches."""
    rng = np.random.default_rng(0)
    image = rng.random((2, 3, 17, 23)).astype(np.float32)
    for patch in (1, 4, 5):
        ours = box_mean(torch.from_numpy(image), patch).numpy()
        assert ours.shape == (2, 3, 17 - patch + 1, 23 - patch + 1)
        lo = patch // 2                    # cv2.blur's window for an even size: anchor at its centre (size // 2)
        for b in range(2):
            for c in range(3):
                ref = cv2.blur(image[b, c], (patch, patch), borderType=cv2.BORDER_REFLECT)
                np.testing.assert_allclose(ours[b, c], ref[lo:lo + ours.shape[2], lo:lo + ours.shape[3]], atol=2e-7)
