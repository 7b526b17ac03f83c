"""Photometric augmentation (pipeline/augment.py): appearance changes, no pixel moves, pair settings shared."""

import pytest
import torch

from pipeline.augment import AUGMENT_DEFAULTS, augment_pair

NEUTRAL = {"gain": (1, 1), "gain_image": (1, 1), "gamma": (1, 1), "contrast": (1, 1), "colour": (1, 1),
           "colour_image": (1, 1), "channel_shuffle": 0.0, "grey": 0.0, "blur": 0.0, "noise": (0, 0)}


def images(b=8):
    torch.manual_seed(0)
    return torch.rand(b, 3, 16, 16) * 0.8 + 0.1, torch.rand(b, 3, 16, 16) * 0.8 + 0.1


def test_neutral_settings_give_the_images_back():
    left, right = images()
    out = augment_pair(left, right, NEUTRAL)
    assert torch.allclose(out[0], left, atol=1e-6) and torch.allclose(out[1], right, atol=1e-6)


def test_the_pair_shares_its_draws_and_each_image_has_its_own():
    left, _ = images()
    pair_only = {**AUGMENT_DEFAULTS, "gain_image": (1, 1), "colour_image": (1, 1), "blur": 0.0, "noise": (0, 0),
                 "channel_shuffle": 0.5, "grey": 0.3}
    a, b = augment_pair(left, left.clone(), pair_only)
    assert torch.allclose(a, b, atol=1e-6) and not torch.allclose(a, left, atol=1e-2)
    a, b = augment_pair(left, left.clone())          # the defaults: per-image gain, colour, blur and noise
    assert not torch.allclose(a, b, atol=1e-3)


def test_no_pixel_moves():
    left = torch.full((4, 3, 16, 16), 0.2)
    left[:, :, 5, 9] = 0.9                               # one bright pixel
    out, _ = augment_pair(left, left.clone(), {**AUGMENT_DEFAULTS, "blur": 0.0, "noise": (0, 0), "grey": 0.0})
    flat = out.mean(1).flatten(1)
    assert (flat.argmax(1) == 5 * 16 + 9).all()
    assert ((out >= 0) & (out <= 1)).all()


def test_channel_shuffle_permutes_and_bad_input_is_refused():
    left = torch.zeros(64, 3, 2, 2)
    left[:, 0], left[:, 1], left[:, 2] = 0.2, 0.5, 0.8
    out, _ = augment_pair(left, left.clone(), {**NEUTRAL, "channel_shuffle": 1.0})
    seen = {tuple(round(v, 3) for v in out[i, :, 0, 0].tolist()) for i in range(64)}
    assert all(sorted(s) == [0.2, 0.5, 0.8] for s in seen) and len(seen) > 3
    with pytest.raises(ValueError, match="unknown augment key"):
        augment_pair(left, left, {"brightness": (0, 1)})
    with pytest.raises(ValueError, match=r"\(2, 3, 2\)"):
        augment_pair(torch.zeros(2, 3, 2), torch.zeros(2, 3, 2))
