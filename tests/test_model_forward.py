"""DCLNet smoke and contract tests on the tiny config (batch 2, 64 points), plus one overfit run."""

import json
import math

import numpy as np
import pytest
import torch

from dclpose.model.backbone import devoxelize_trilinear, voxel_index, voxelize_mean
from dclpose.model.config import DCLConfig
from dclpose.model.geometry import rotation_6d_to_matrix
from dclpose.model.losses import add_distance, dcl_loss
from dclpose.model.network import DCLNet

ABLATIONS = [
    dict(),
    dict(fda="none"),
    dict(fda="p2p"),
    dict(fda="c2c"),
    dict(use_confidence=False),
    dict(fda="p2p", use_confidence=False),
    dict(pose_head="lsq"),
    dict(pose_head="lsq", fda="c2c", use_confidence=False),
    dict(refine_iters=0),
    dict(refine_detach=False),
]


def make_batch(B=2, N=64, seed=0):
    """Synthetic fixed batch: a random box-like cloud (diameter 1), a random pose, the observation
    the posed points facing the camera (centred on their centroid), colours = position in the box.

    Returns points_obs, colors_obs, points_model, colors_model, R_gt (B, 3, 3), t_gt_norm (B, 3).
    """
    g = torch.Generator().manual_seed(seed)
    out = {k: [] for k in ("po", "co", "pm", "cm", "R", "t")}
    for _ in range(B):
        dense = (torch.rand(512, 3, generator=g) - 0.5) * torch.tensor([1.0, 0.6, 0.3])
        dense = dense / torch.cdist(dense, dense).max()  # diameter 1 (normalised units)
        col = (dense - dense.min(0).values) / (dense.max(0).values - dense.min(0).values)
        R = rotation_6d_to_matrix(torch.randn(6, generator=g))
        t = torch.tensor([0.0, 0.0, 5.0]) + 0.1 * torch.randn(3, generator=g)
        cam = dense @ R.T + t
        visible = torch.nonzero(cam[:, 2] < cam[:, 2].median()).squeeze(1)
        oi = visible[torch.randperm(len(visible), generator=g)[:N]]
        mi = torch.randperm(512, generator=g)[:N]
        centre = cam[oi].mean(0)
        for k, v in zip(out, (cam[oi] - centre, col[oi], dense[mi], col[mi], R, t - centre)):
            out[k].append(v)
    return [torch.stack(out[k]) for k in ("po", "co", "pm", "cm", "R", "t")]


def test_config_roundtrip_and_presets():
    for cfg in (DCLConfig.tiny(), DCLConfig.demo(), DCLConfig.paper(), DCLConfig.tiny(fda="c2c", pose_head="lsq")):
        d = json.loads(json.dumps(cfg.to_dict()))
        assert DCLConfig.from_dict(d) == cfg
    with pytest.raises(ValueError, match="unknown"):
        DCLConfig.from_dict({"not_a_field": 1})
    with pytest.raises(ValueError):
        DCLConfig(fda="p3p")
    with pytest.raises(ValueError):
        DCLConfig(fda="none", pose_head="lsq")
    with pytest.raises(ValueError):
        DCLConfig(grid=8, voxel_channels=(8, 16, 32, 64))  # coarsest grid would be 1
    n = sum(p.numel() for p in DCLNet(DCLConfig.demo()).parameters())
    assert 2e6 < n < 4e6


@pytest.mark.parametrize("overrides", ABLATIONS, ids=lambda d: ",".join(f"{k}={v}" for k, v in d.items()) or "full")
def test_forward_backward_every_parameter_trained(overrides):
    torch.manual_seed(0)
    cfg = DCLConfig.tiny(**overrides)
    net = DCLNet(cfg).train()
    po, co, pm, cm, R_gt, t_gt = make_batch()
    B, N_X, N_Y, K = 2, cfg.n_obs, cfg.n_model, cfg.refine_iters
    out = net(po, co, pm, cm)

    assert out["R"].shape == (B, 3, 3) and out["t_norm"].shape == (B, 3)
    assert out["R_iters"].shape == (B, K + 1, 3, 3) and out["t_iters"].shape == (B, K + 1, 3)
    assert out["pose_confidence"].shape == (B,)
    assert torch.equal(out["R"], out["R_iters"][:, -1])
    has_obs_half = cfg.fda in ("none", "p2p", "both") and cfg.use_confidence
    has_model_half = cfg.fda in ("none", "c2c", "both") and cfg.use_confidence
    assert (out["conf_obs"] is not None) == has_obs_half
    assert (out["conf_model"] is not None) == has_model_half
    if has_obs_half:
        assert out["conf_obs"].shape == (B, N_X) and ((out["conf_obs"] > 0) & (out["conf_obs"] < 1)).all()
    if has_model_half:
        assert out["conf_model"].shape == (B, N_Y)
    assert (out["points_obs_in_object"] is not None) == cfg.has_p2p
    assert (out["points_model_in_camera"] is not None) == cfg.has_c2c
    if cfg.has_p2p:
        assert out["points_obs_in_object"].shape == (B, N_X, 3)
    if cfg.has_c2c:
        assert out["points_model_in_camera"].shape == (B, N_Y, 3)
    for k, v in out.items():
        assert v is None or torch.isfinite(v).all(), k

    Rs = out["R_iters"].reshape(-1, 3, 3)
    eye = torch.eye(3).expand_as(Rs)
    torch.testing.assert_close(Rs @ Rs.transpose(1, 2), eye, atol=1e-5, rtol=0)
    torch.testing.assert_close(torch.det(Rs), torch.ones(len(Rs)), atol=1e-5, rtol=0)

    losses = dcl_loss(out, po, pm, R_gt, t_gt, cfg)
    assert all(torch.isfinite(v) for v in losses.values())
    losses["loss"].backward()
    untrained = [n for n, p in net.named_parameters() if p.grad is None or not p.grad.abs().sum() > 0]
    assert not untrained, untrained
    assert all(torch.isfinite(p.grad).all() for p in net.parameters())


@pytest.mark.parametrize(
    "overrides", [dict(), dict(fda="none"), dict(fda="c2c", pose_head="lsq")], ids=["full", "none", "c2c-lsq"]
)
@pytest.mark.parametrize("train", [False, True], ids=["eval", "train"])
def test_forward_is_encode_model_plus_pose_graph(overrides, train):
    torch.manual_seed(0)
    cfg = DCLConfig.tiny(**overrides)
    net = DCLNet(cfg).train(train)
    po, co, pm, cm, _, _ = make_batch()
    with torch.no_grad():
        full = net(po, co, pm, cm)
        feats = net.encode_model(pm, cm)
        split = net.forward_with_model_features(po, co, feats, pm)
    assert feats.shape == (2, cfg.n_model, net.model_feature_dim)
    assert full.keys() == split.keys()
    for k in full:
        assert (full[k] is None) == (split[k] is None), k
        if full[k] is not None:
            assert torch.equal(full[k], split[k]), k


def test_model_features_are_per_object():
    """Model features of one object do not depend on the rest of the batch (eval mode)."""
    net = DCLNet(DCLConfig.tiny()).eval()
    _, _, pm, cm, _, _ = make_batch()
    with torch.no_grad():
        both = net.encode_model(pm, cm)
        one = net.encode_model(pm[1:], cm[1:])
    torch.testing.assert_close(both[1:], one, atol=1e-6, rtol=0)


def test_bad_shapes_raise():
    net = DCLNet(DCLConfig.tiny()).eval()
    po, co, pm, cm, _, _ = make_batch()
    feats = net.encode_model(pm, cm)
    with pytest.raises(ValueError, match="model_features"):
        net.forward_with_model_features(po, co, feats[..., :-1], pm)
    with pytest.raises(ValueError, match="colors_obs"):
        net.forward_with_model_features(po, co[:, :10], feats, pm)
    with pytest.raises(ValueError, match="points_model"):
        net.encode_model(pm[..., :2], cm)


def test_voxelize_mean_matches_numpy():
    G, h = 4, 0.75
    pts = torch.rand(2, 50, 3) * 2.0 - 1.0  # some beyond [-h, h]: clamped into the border voxels
    feats = torch.cat([torch.ones(2, 50, 1), torch.randn(2, 50, 2)], dim=-1)
    vox = voxelize_mean(pts, feats, G, h).numpy()
    ijk = np.clip(np.floor((pts.numpy() + h) / (2 * h / G)), 0, G - 1).astype(int)
    ref = np.zeros((2, 3, G, G, G))
    for b in range(2):
        for c in range(3):
            for i, j, k in {tuple(v) for v in ijk[b]}:
                sel = (ijk[b] == (i, j, k)).all(1)
                ref[b, c, i, j, k] = feats[b, sel, c].numpy().mean()
    np.testing.assert_allclose(vox, ref, atol=1e-6)
    assert voxel_index(pts, G, h).max() < G**3


@pytest.mark.parametrize("stride", [1, 2, 4])
def test_trilinear_devoxelize_reproduces_affine_fields(stride):
    """Trilinear interpolation is exact for an affine field sampled at the voxel centres; this
    checks the corner indexing, the weights and the stride-2 centre alignment together."""
    G, h = 8, 0.75
    g, c0 = G // stride, 2 * h / G
    centres = -h + 0.5 * c0 + torch.arange(g) * c0 * stride  # stage voxel centres (module docstring)
    cx, cy, cz = torch.meshgrid(centres, centres, centres, indexing="ij")
    A = torch.tensor([[1.0, -2.0, 0.5], [0.3, 0.0, 1.0]])
    field = torch.einsum("cd,dxyz->cxyz", A, torch.stack([cx, cy, cz])) + torch.tensor([0.1, -0.2]).view(2, 1, 1, 1)
    volume = torch.stack([field, 2 * field])  # (B=2, C=2, g, g, g)
    lo, hi = float(centres[0]), float(centres[-1])
    pts = lo + torch.rand(2, 40, 3) * (hi - lo)
    got = devoxelize_trilinear(volume, pts, h, G, stride)  # (2, 40, 2)
    expect = pts @ A.T + torch.tensor([0.1, -0.2])
    torch.testing.assert_close(got, torch.stack([expect[0], 2 * expect[1]]), atol=1e-5, rtol=0)


def test_refinement_composes_in_the_object_frame(monkeypatch):
    """R_k = R_{k-1} dR_k, t_k = R_{k-1} dt_k + t_{k-1} for a fixed residual (dR, dt)."""
    torch.manual_seed(0)
    cfg = DCLConfig.tiny(refine_iters=2)
    net = DCLNet(cfg).eval()
    dR = rotation_6d_to_matrix(torch.randn(6))
    dt = torch.tensor([0.01, -0.02, 0.03])
    fixed_residual = lambda f: (dR.expand(f.shape[0], 3, 3), dt.expand(f.shape[0], 3))  # noqa: E731
    monkeypatch.setattr(net.refiner.regress, "forward", fixed_residual)
    po, co, pm, cm, _, _ = make_batch()
    with torch.no_grad():
        out = net(po, co, pm, cm)
    for k in (1, 2):
        R_prev, t_prev = out["R_iters"][:, k - 1], out["t_iters"][:, k - 1]
        torch.testing.assert_close(out["R_iters"][:, k], R_prev @ dR, atol=1e-6, rtol=0)
        torch.testing.assert_close(out["t_iters"][:, k], (R_prev @ dt) + t_prev, atol=1e-6, rtol=0)


@pytest.mark.slow
def test_overfits_one_batch_below_2mm():
    """Tiny config memorises one fixed batch: ADD < 0.02 (2 mm for a 0.1 m object) in eval mode."""
    torch.manual_seed(0)
    cfg = DCLConfig.tiny()
    net = DCLNet(cfg)
    po, co, pm, cm, R_gt, t_gt = make_batch()
    steps = 300
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda i: 0.5 * (1 + math.cos(math.pi * i / steps)))
    net.train()
    for _ in range(steps):
        loss = dcl_loss(net(po, co, pm, cm), po, pm, R_gt, t_gt, cfg)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
    net.eval()
    with torch.no_grad():
        out = net(po, co, pm, cm)
    scale_m = 0.1
    add_head_m = add_distance(out["R_iters"][:, 0], out["t_iters"][:, 0], R_gt, t_gt, pm) * scale_m
    add_final_m = add_distance(out["R"], out["t_norm"], R_gt, t_gt, pm) * scale_m
    assert add_head_m.max() < 0.002, add_head_m
    assert add_final_m.max() < 0.002, add_final_m
