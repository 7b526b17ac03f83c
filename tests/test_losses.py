"""Losses: finite at pitch 0 and V_y at infinity, disentangled gradients, rotation terms that constrain."""


import pytest
import torch

from model import camera
from model.losses import (DENSE_PARAMS, LOSSES, VP_PARAMS, WC_PARAMS, WEIGHTINGS, build_loss,
                          rotation_terms)
from model.network import PARAMS, ParamScaler, build_model

STATS = {"fx": (100.0, 20.0), "fy": (100.0, 20.0), "px": (74.5, 1.0), "py": (74.5, 1.0), "b": (0.5, 0.15),
         "d": (8.0, 4.0), "tx": (0.4, 0.2), "ty": (-0.45, 0.15), "tz": (0.25, 0.15), "pitch": (0.0, 0.3),
         "X": (10.0, 8.0), "Y": (1.0, 3.0), "Z": (-1.4, 0.3)}
STATS = {k: {"mean": m, "std": s} for k, (m, s) in STATS.items()}


def batch(B=4, pitch=0.0, dtype=torch.float64, dense=False):
    g = torch.Generator().manual_seed(0)
    phys = torch.tensor([[100.0, 100.0, 74.5, 74.5, 0.5, 8.0, 0.4, -0.45, 0.25, pitch]], dtype=dtype).repeat(B, 1)
    phys = phys * (1 + 0.1 * torch.rand(B, 10, generator=g, dtype=dtype))
    phys[:, 9] = pitch
    out = {"params": phys, "uv": torch.tensor([[40.0, 120.0]], dtype=dtype).repeat(B, 1)}
    if dense:
        out["dense"] = torch.cat([torch.rand(B, 16, 2, generator=g, dtype=dtype) * 150,
                                  2 + 10 * torch.rand(B, 16, 1, generator=g, dtype=dtype)], -1)
        out["dense_mask"] = torch.rand(B, 16, generator=g) > 0.2
    return out


def make(loss, weighting="uncertainty", dense=0):
    scaler = ParamScaler(STATS).double()
    return build_loss({"loss": loss, "weighting": weighting, "dense_points": dense}, scaler, STATS).double()


def prediction(b, noise=0.3, requires_grad=True):
    scaler = ParamScaler(STATS).double()
    g = torch.Generator().manual_seed(1)
    norm = scaler.normalise(b["params"]) + noise * torch.randn(b["params"].shape, generator=g, dtype=torch.float64)
    R = camera.world_to_optical_rotation(camera.pitch_to_rotation(b["params"][:, 9]))
    rot = R + 0.1 * torch.randn(R.shape, generator=g, dtype=torch.float64)   # not orthonormal
    log_scale = 0.5 * torch.randn(norm.shape, generator=g, dtype=torch.float64) - 1.0
    return {"params": norm.requires_grad_(requires_grad), "rotation": rot.requires_grad_(requires_grad),
            "log_scale": log_scale.requires_grad_(requires_grad)}


@pytest.mark.parametrize("loss", LOSSES)
@pytest.mark.parametrize("weighting", WEIGHTINGS)
def test_losses_are_finite_at_pitch_zero_and_per_sample(loss, weighting):
    b = batch(pitch=0.0)   # V_z has w = -sin(pitch) = 0 here and V_y always has w = 0
    losses, metrics = make(loss, weighting)(prediction(b), b)
    assert losses["total"].shape == (4,)
    for name, value in {**losses, **metrics}.items():
        assert value.shape == (4,), name
        assert torch.isfinite(value).all(), name
    losses["total"].sum().backward()


def grad_of(value, pred):
    g = torch.autograd.grad(value.sum(), [pred["params"], pred["rotation"]], allow_unused=True, retain_graph=True)
    return [torch.zeros_like(t) if x is None else x for x, t in zip(g, [pred["params"], pred["rotation"]])]


GROUPS = (("3d", PARAMS), ("vp", VP_PARAMS), ("wc", WC_PARAMS))   # the disentangled terms: group, parameters


def test_each_disentangled_term_moves_with_its_own_parameter_only(one_thread):
    """d(term k) / d(pred j) is zero for j != k and not for j == k, on the per-term values CalibrationLoss.forward
    reports (metrics "3d/k", "vp/k", "wc/k"): moving one predicted parameter changes its own terms, bit for bit
    no other (term k reads the ground truth of every other parameter)."""
    b = batch(pitch=0.1)
    loss = make("ugcl-vp-wc-r")
    pred = prediction(b, requires_grad=False)
    _, base = loss(pred, b)
    for j, name in enumerate(PARAMS):
        moved = pred["params"].clone()
        moved[:, j] += 0.1
        _, metrics = loss({**pred, "params": moved}, b)
        for group, names in GROUPS:
            for k in names:
                changed = (metrics[f"{group}/{k}"] != base[f"{group}/{k}"]).any().item()
                assert changed == (k == name), (group, k, "moved", name)


@pytest.mark.parametrize("group", ["3d", "vp", "wc", "3d_dense"])
def test_disentangled_groups_are_sums_of_one_parameter_terms(group, one_thread):
    """Autograd through CalibrationLoss.forward: each group loss (the mean of its terms) has a gradient on every
    parameter of the group and on no other, and its Hessian in the predicted parameters is diagonal: the
    gradient reaching parameter k does not depend on any other predicted parameter j, per sample and across
    samples. Were the terms to take prediction and ground truth the wrong way round, each would couple the
    predictions it reads and the Hessian would not be diagonal."""
    names = {**dict(GROUPS), "3d_dense": DENSE_PARAMS}[group]
    b = batch(pitch=0.1, dense=group == "3d_dense")
    loss = make("ugcl-vp-wc-r", dense=16 if group == "3d_dense" else 0)
    pred = prediction(b, requires_grad=False)
    n = b["params"].numel()
    value = lambda params: loss({**pred, "params": params}, b)[0][group].sum()
    params = pred["params"].clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(value(params), params)
    for k, name in enumerate(PARAMS):
        assert (grad[:, k].abs() > 0).all() == (name in names), (group, name, grad[:, k])
    hessian = torch.autograd.functional.hessian(value, pred["params"].clone()).reshape(n, n)
    off_diagonal = hessian - torch.diag(torch.diagonal(hessian))
    assert off_diagonal.abs().max() == 0, (group, off_diagonal.abs().max())
    assert torch.diagonal(hessian).abs().max() > 0, group    # the check sees curvature where there is one


def test_projection_terms_exclude_what_they_do_not_depend_on():
    b = batch(pitch=0.05)
    pred = prediction(b)
    losses, _ = make("ugcl-vp")(pred, b)
    g_params, g_rot = grad_of(losses["vp"], pred)
    for name in ("fx", "b", "d", "tx", "ty", "tz"):   # fx: V_y is at infinity along u whatever fx is
        assert g_params[:, PARAMS.index(name)].abs().max() == 0, name
    assert g_rot.abs().max() == 0
    for name in VP_PARAMS:
        assert g_params[:, PARAMS.index(name)].abs().sum() > 0, name


def published_rotation_terms(pitch_pred: torch.Tensor) -> torch.Tensor:
    """The published code's rotation loss: orthonormality of R(predicted pitch), zero for every prediction."""
    R = camera.world_to_optical_rotation(camera.pitch_to_rotation(pitch_pred))
    eye = torch.eye(3, dtype=R.dtype, device=R.device)
    return (R @ R.transpose(-1, -2) - eye).abs().mean((-1, -2)) + (torch.linalg.det(R) - 1).abs()


def test_rotation_terms_constrain_the_rotation_head_and_the_published_ones_do_not():
    b = batch(pitch=0.2)
    pred = prediction(b)
    losses, _ = make("ugcl-vp-wc-r")(pred, b)
    for term in ("r_orth", "r_gt", "r_cons"):
        _, g_rot = grad_of(losses[term], pred)
        assert g_rot.abs().sum() > 0, term       # non-orthonormal prediction: a real gradient
    g_params, _ = grad_of(losses["r_cons"], pred)
    assert g_params[:, PARAMS.index("pitch")].abs().sum() > 0   # ties the pitch head to the rotation head
    # the published code: orthonormality of R(predicted pitch) holds identically, gradient zero
    pitch = torch.linspace(-0.5, 0.5, 7, dtype=torch.float64, requires_grad=True)
    value = published_rotation_terms(pitch)
    (grad,) = torch.autograd.grad(value.sum(), pitch)
    assert value.abs().max() < 1e-12 and grad.abs().max() < 1e-12
    # and ours is zero exactly when the head is right
    R = camera.world_to_optical_rotation(camera.pitch_to_rotation(pitch.detach()))
    terms = rotation_terms(R, pitch.detach(), pitch.detach())
    assert all(t.abs().max() < 1e-12 for t in terms.values())


def test_sigmoid_weights_collapse_and_uncertainty_does_not(one_thread):
    b = batch()
    history = {}
    for weighting in ("sigmoid", "uncertainty"):
        loss = make("ugcl-vp-wc", weighting)
        opt = torch.optim.SGD(loss.parameters(), lr=1.0)
        pred = prediction(b, requires_grad=False)
        history[weighting] = []
        for _ in range(300):
            opt.zero_grad()
            total, metrics = loss(pred, b)
            total["total"].mean().backward()
            opt.step()
            history[weighting].append({k: v.mean().item() for k, v in metrics.items() if k.startswith("w_")})
    sig = history["sigmoid"]
    for name in sig[0]:
        series = [h[name] for h in sig]
        assert all(b < a for a, b in zip(series, series[1:])), name   # d total / d omega = L > 0: always down
        assert series[-1] < 0.5
    assert sig[-1]["w_cam"] < 0.1                                      # the paper's omega heads for zero
    unc = history["uncertainty"][-1]
    assert min(unc.values()) > 0.5   # exp(-s) settles at 1 / L: the gradient of + s stops it


def test_dense_term_uses_the_map_and_skips_d():
    b = batch(dense=True)
    pred = prediction(b)
    losses, _ = make("cpl", dense=16)(pred, b)
    assert torch.isfinite(losses["3d_dense"]).all()
    g_params, _ = grad_of(losses["3d_dense"], pred)
    assert g_params[:, PARAMS.index("d")].abs().max() == 0
    for name in DENSE_PARAMS:
        assert g_params[:, PARAMS.index(name)].abs().sum() > 0, name


def test_perfect_prediction_gives_zero_proxy_terms():
    b = batch(pitch=0.0)
    scaler = ParamScaler(STATS).double()
    R = camera.world_to_optical_rotation(camera.pitch_to_rotation(b["params"][:, 9]))
    losses, _ = make("ugcl-vp-wc-r", "fixed")({"params": scaler.normalise(b["params"]), "rotation": R,
                                               "log_scale": torch.zeros(4, 10, dtype=torch.float64)}, b)
    for name in ("cam", "3d", "vp", "wc", "rot", "total"):
        assert losses[name].abs().max() < 1e-9, name


def test_models_forward_and_unknown_keys():
    stats = {k: v for k, v in STATS.items()}
    x = {"left": torch.rand(2, 3, 64, 64), "right": torch.rand(2, 3, 64, 64)}
    for name in ("ugcl", "deepfocal", "deephomo"):
        model = build_model({"model": name}, stats)
        out = model(x)
        assert out["params"].shape == (2, 10) and out["rotation"].shape == (2, 3, 3)
    separate = build_model({"shared_towers": False}, stats)
    assert separate.net.left is not separate.net.right
    with pytest.raises(ValueError, match="unknown model config key"):
        build_model({"backbon": "small"}, stats)
    with pytest.raises(ValueError, match="loss config loss: must be one of baseline"):
        build_loss({"loss": "ugcl-xyz"}, ParamScaler(STATS), STATS)


def test_3d_proxy_does_not_push_a_negative_disparity_further_negative():
    """Without a floor, a predicted d < 0 puts the point behind the camera, the proxy error saturates as d -> -inf
    and its gradient pushes d there (it did in training: d errors grew from 5 to 25 px). With the floor (the
    smallest training d) the proxy has no gradient below it, and the MAE pulls d back towards the truth."""
    b = batch()
    loss = make("cpl")
    scaler = ParamScaler(STATS).double()
    i = PARAMS.index("d")
    for d_phys, proxy_grad_expected in ((-2.0, False), (4.0, True)):
        pred = prediction(b, noise=0.0)
        with torch.no_grad():
            pred["params"][:, i] = scaler.normalise(torch.full((4, 10), d_phys, dtype=torch.float64))[:, i]
        losses, _ = loss(pred, b)
        g_proxy = torch.autograd.grad(losses["3d"].sum(), pred["params"], retain_graph=True)[0][:, i]
        g_total = torch.autograd.grad(losses["total"].sum(), pred["params"])[0][:, i]
        assert (g_proxy.abs() > 0).all() == proxy_grad_expected, (d_phys, g_proxy)
        assert (g_total < 0).all()    # gradient descent raises d towards the truth (about 8 px) in both cases


def test_one_config_check_names_the_nearest_key():
    from model.config import check_keys, unknown_keys_message
    assert unknown_keys_message({"lr": 1}, {"lr": 0, "seed": 0}, "x") == ""
    message = unknown_keys_message({"wieghting": 1, "zzz": 2}, {"weighting": 0, "loss": 0}, "loss config")
    assert message == ("unknown loss config key(s) 'wieghting' (did you mean 'weighting'?), 'zzz'; "
                       "known: ['loss', 'weighting']")
    with pytest.raises(ValueError, match="did you mean 'weighting'"):
        build_loss({"wieghting": "fixed"}, None, {})
    with pytest.raises(KeyError, match="zzz"):
        check_keys({"zzz": 1}, {}, "x", KeyError)


# --- the σ heads: a Laplace NLL beside the paper's losses -----------------------------------

def test_sigma_nll_by_hand():
    """|x - μ| / s + log s on the normalised parameters, mean over the ten, and σ (std) = √2 s std in metrics."""
    import math
    b = batch(B=2)
    scaler = ParamScaler(STATS).double()
    offsets = torch.linspace(-0.5, 0.4, 10, dtype=torch.float64)            # μ - x, normalised
    scales = torch.linspace(0.1, 1.0, 10, dtype=torch.float64)              # s, normalised
    pred = {"params": scaler.normalise(b["params"]) + offsets, "log_scale": scales.log().repeat(2, 1),
            "rotation": camera.world_to_optical_rotation(camera.pitch_to_rotation(b["params"][:, 9]))}
    by_hand = sum(abs(o) / s + math.log(s) for o, s in zip(offsets.tolist(), scales.tolist())) / 10
    for weight in (0.0, 2.0):
        loss = build_loss({"loss": "cpl", "weighting": "fixed", "sigma_weight": weight}, scaler, STATS).double()
        losses, metrics = loss(pred, b)
        assert losses["sigma"].tolist() == pytest.approx([by_hand] * 2, abs=1e-12)
        paper = (losses["cam"] + losses["3d"]) / 2                          # fixed weighting, two groups
        assert torch.allclose(losses["total"], paper + weight * by_hand, atol=1e-12)
    fx = PARAMS.index("fx")
    assert metrics["sigma/fx"].tolist() == pytest.approx([math.sqrt(2) * scales[fx].item() * 20.0] * 2)
    # fx: |μ - x| = 0.5 against the 68 % half-width s ln(1/0.32) = 0.114: outside; θp: 0.4 against 1.14: inside
    assert metrics["in68/fx"].tolist() == [0.0, 0.0] and metrics["in68/pitch"].tolist() == [1.0, 1.0]


@pytest.mark.parametrize("loss", LOSSES)
def test_sigma_term_gives_mu_no_gradient(loss):
    b = batch(pitch=0.1)
    pred = prediction(b)
    losses, _ = make(loss)(pred, b)
    g_mu, g_rot = grad_of(losses["sigma"], pred)
    assert g_mu.abs().max() == 0 and g_rot.abs().max() == 0
    (g_s,) = torch.autograd.grad(losses["sigma"].sum(), pred["log_scale"], retain_graph=True)
    assert (g_s.abs() > 0).all()
    # the total's gradient on μ is the paper's, whatever the σ weight
    g_total = grad_of(losses["total"], pred)[0]
    scaler = ParamScaler(STATS).double()
    off = build_loss({"loss": loss, "sigma_weight": 0.0}, scaler, STATS).double()(pred, b)[0]["total"]
    assert torch.equal(g_total, grad_of(off, pred)[0])


@pytest.mark.parametrize("name", ["ugcl", "deephomo"])
def test_sigma_heads_leave_every_other_weight_gradient_unchanged(name):
    """The σ heads read detached features: with or without their NLL, every weight but theirs gets the same
    gradient (towers, parallax branch, heads, rotation), and theirs get one only from the NLL."""
    torch.manual_seed(0)
    model = build_model({"model": name}, STATS)
    x = {"left": torch.rand(2, 3, 48, 48), "right": torch.rand(2, 3, 48, 48), "uv": torch.full((2, 2), 20.0),
         "params": batch(B=2, pitch=0.05, dtype=torch.float32)["params"]}
    grads = {}
    for weight in (0.0, 1.0):
        loss = build_loss({"sigma_weight": weight}, model.scaler, STATS)
        model.zero_grad()
        loss(model(x), x)[0]["total"].sum().backward()
        grads[weight] = {k: None if p.grad is None else p.grad.clone() for k, p in model.named_parameters()}
    sigma_keys = [k for k in grads[1.0] if ".log_scale." in k]
    assert sigma_keys
    for k, g in grads[1.0].items():
        if k in sigma_keys:
            assert grads[0.0][k].abs().max() == 0 and g.abs().max() > 0, k
        else:
            assert (g is None and grads[0.0][k] is None) or torch.equal(g, grads[0.0][k]), k


@pytest.fixture
def one_thread():
    """Tiny tensors: with two threads on a busy machine each step waits on the pool (0.2 s instead of 7 ms)."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def test_sigma_heads_learn_where_the_labels_are_noisy(one_thread):
    """Features (x, flag): the label is x plus Laplace noise of scale 0.05 (flag 0) or 0.4 (flag 1), normalised.
    The heads, trained on the baseline loss with the σ term, learn s of about those scales per group."""
    from model.network import ParamHeads
    g = torch.Generator().manual_seed(0)
    n = 1024
    flag = (torch.arange(n) % 2).double()
    feats = torch.stack([torch.randn(n, generator=g, dtype=torch.float64), flag], -1)
    u = torch.rand(n, 10, generator=g, dtype=torch.float64) - 0.5
    noise = -u.sign() * torch.log1p(-2 * u.abs()) * (0.05 + 0.35 * flag)[:, None]     # Laplace(0, 0.05 or 0.4)
    scaler = ParamScaler(STATS).double()
    gt = scaler.physical(feats[:, :1] + noise)
    heads = ParamHeads(2, (32,)).double()
    loss = build_loss({"loss": "baseline"}, scaler, STATS).double()
    opt = torch.optim.Adam(heads.parameters(), lr=1e-2)
    for _ in range(300):
        opt.zero_grad()
        loss(heads(feats), {"params": gt})[0]["total"].mean().backward()
        opt.step()
    s = heads(feats)["log_scale"].detach().exp()
    quiet, noisy = s[flag == 0].median().item(), s[flag == 1].median().item()
    assert 0.03 < quiet < 0.09 and 0.3 < noisy < 0.55, (quiet, noisy)


def test_a_checkpoint_without_sigma_heads_is_refused_clearly():
    from model.network import CheckpointError, load_weights
    model = build_model({"model": "deepfocal"}, STATS)
    old = {k: v for k, v in model.state_dict().items() if ".log_scale." not in k}
    with pytest.raises(CheckpointError, match="without σ heads"):
        load_weights(model, old, "old.pt")
    load_weights(model, model.state_dict(), "new.pt")
    with pytest.raises(ValueError, match=r"sigma_weight: must be a number in \[0, inf\)"):
        build_loss({"sigma_weight": -1.0}, ParamScaler(STATS), STATS)
