"""What the network's outputs mean: fx tied to fy by square pixels and the ingest's stretch."""

import pytest
import torch

from model.network import build_model
from model.parameters import PARAMS

STATS = {p: {"mean": m, "std": s} for p, m, s in zip(PARAMS, (30, 40, 24, 24, 5, 0.5, 0.1, 0.3, 0.1, 0.2),
                                                      (10, 12, 1, 1, 3, 0.2, 0.2, 0.2, 0.1, 0.3))}


def pair(b=3):
    torch.manual_seed(0)
    return {"left": torch.rand(b, 3, 48, 48), "right": torch.rand(b, 3, 48, 48)}


@pytest.mark.parametrize("sweep", [False, True])
def test_square_pixels_tie_fx_to_fy_through_the_stretch(sweep):
    model = build_model({"derotate": sweep, "sweep": sweep}, STATS).eval()
    batch = {**pair(), "scale": torch.tensor([[48 / 800, 48 / 600], [0.1, 0.1], [48 / 2048, 48 / 1024]])}
    out = model.predict_with_sigma(batch)
    fx, fy = out["params"][:, PARAMS.index("fx")], out["params"][:, PARAMS.index("fy")]
    ratio = batch["scale"][:, 0] / batch["scale"][:, 1]
    assert torch.allclose(fx, fy * ratio, rtol=1e-6)
    sx, sy = out["sigma"][:, PARAMS.index("fx")], out["sigma"][:, PARAMS.index("fy")]
    assert torch.allclose(sx, sy * ratio, rtol=1e-5)
    # in the original pixels: fx = fy
    assert torch.allclose(fx / batch["scale"][:, 0], fy / batch["scale"][:, 1], rtol=1e-6)


def test_two_free_focal_heads_without_square_pixels():
    model = build_model({"square_pixels": False}, STATS).eval()
    out = model.predict_with_sigma({**pair(), "scale": torch.tensor([[0.06, 0.08]] * 3)})
    fx, fy = out["params"][:, PARAMS.index("fx")], out["params"][:, PARAMS.index("fy")]
    assert not torch.allclose(fx, fy * 0.75, rtol=1e-3)


def test_a_batch_without_scale_is_a_square_stored_image():
    model = build_model({}, STATS).eval()
    out = model.predict_with_sigma(pair())
    assert torch.allclose(out["params"][:, 0], out["params"][:, 1], rtol=1e-6)


def test_sweep_alone_heads_do_not_read_the_towers():
    model = build_model({"derotate": True, "sweep_alone": ["fx", "fy", "pitch"]}, STATS)
    out = model({**pair(2), "scale": torch.tensor([[0.06, 0.08]] * 2)})
    for name, reads_towers in (("fy", False), ("pitch", False), ("fx", False), ("d", True), ("px", True)):
        model.zero_grad()
        out["params"][:, PARAMS.index(name)].sum().backward(retain_graph=True)
        tower = sum(p.grad.abs().sum().item() for p in model.net.left.parameters() if p.grad is not None)
        assert (tower > 0) == reads_towers, name


def test_sweep_alone_is_checked():
    with pytest.raises(ValueError, match="sweep_alone"):
        build_model({"derotate": True, "sweep_alone": ["b"]}, STATS)
    with pytest.raises(ValueError, match="needs the sweep"):
        build_model({"derotate": False, "sweep_alone": ["fy"]}, STATS)


@pytest.mark.parametrize("aspect_input", [True, False])
def test_the_heads_read_the_original_aspect_when_asked(aspect_input):
    model = build_model({"aspect_input": aspect_input}, STATS).eval()
    images = pair(1)
    fy = [model.predict_with_sigma({**images, "scale": torch.tensor([scale])})["params"][0, PARAMS.index("fy")]
          for scale in ([0.1, 0.1], [0.06, 0.08])]
    assert (not torch.isclose(fy[0], fy[1], rtol=1e-6)) == aspect_input


def test_edge_orientation_is_twice_the_gradient_angle_of_opencv():
    import cv2
    import numpy as np
    from model.backbones import edge_orientation

    rng = np.random.default_rng(0)
    grey = cv2.GaussianBlur(rng.random((40, 40)).astype(np.float32), (7, 7), 2.0)
    images = torch.from_numpy(grey)[None, None].expand(1, 3, 40, 40).contiguous()
    channels = edge_orientation(images)[0].numpy()
    gx = cv2.Sobel(grey, cv2.CV_64F, 1, 0, ksize=1)    # [-1, 0, 1]: the same differences, independently
    gy = cv2.Sobel(grey, cv2.CV_64F, 0, 1, ksize=1)
    inner = (slice(1, -1), slice(1, -1))
    strong = np.hypot(gx, gy)[inner] > 1e-3
    expected = np.angle(np.exp(2j * np.arctan2(gy, gx)))[inner][strong]
    got = np.arctan2(channels[1], channels[0])[inner][strong]
    assert np.abs(np.angle(np.exp(1j * (got - expected)))).max() < 1e-4
    magnitude = np.hypot(channels[0], channels[1])[inner]
    assert np.allclose(magnitude, (np.hypot(gx, gy) / 2 / (np.hypot(gx, gy) / 2 + 0.05))[inner], atol=1e-5)
