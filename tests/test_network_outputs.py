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

