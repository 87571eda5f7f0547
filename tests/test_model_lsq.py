"""Weighted Kabsch (the least-squares ablation head)."""

import pytest
import torch
from scipy.spatial.transform import Rotation

from dclpose.model.config import DCLConfig
from dclpose.model.lsq import weighted_kabsch
from dclpose.model.network import DCLNet


def known_problem(dtype, B=3, N=40, seed=0):
    g = torch.Generator().manual_seed(seed)
    R = torch.from_numpy(Rotation.random(B, random_state=seed).as_matrix()).to(dtype)
    t = torch.randn(B, 3, generator=g).to(dtype)
    src = (torch.rand(B, N, 3, generator=g) - 0.5).to(dtype)
    dst = src @ R.transpose(1, 2) + t.unsqueeze(1)
    weights = torch.softmax(3 * torch.randn(B, N, generator=g), dim=-1).to(dtype)  # random confidences
    return src, dst, weights, R, t


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_recovers_known_pose_from_perfect_correspondences(dtype):
    src, dst, weights, R, t = known_problem(dtype)
    for w in (weights, None):
        R_est, t_est = weighted_kabsch(src, dst, w)
        torch.testing.assert_close(R_est, R, atol=1e-5, rtol=0)
        torch.testing.assert_close(t_est, t, atol=1e-5, rtol=0)


def test_zero_weight_outliers_are_ignored():
    src, dst, weights, R, t = known_problem(torch.float64)
    dst = dst.clone()
    dst[:, :10] += 5.0  # gross outliers ...
    weights = weights.clone()
    weights[:, :10] = 0.0  # ... with zero confidence
    R_est, t_est = weighted_kabsch(src, dst, weights)
    torch.testing.assert_close(R_est, R, atol=1e-9, rtol=0)
    torch.testing.assert_close(t_est, t, atol=1e-9, rtol=0)


def test_mirrored_correspondences_still_give_a_rotation():
    src, _, _, _, _ = known_problem(torch.float64)
    dst = src * torch.tensor([-1.0, 1.0, 1.0], dtype=torch.float64)  # best orthogonal fit is a reflection
    R_est, _ = weighted_kabsch(src, dst)
    torch.testing.assert_close(torch.det(R_est), torch.ones(3, dtype=torch.float64), atol=1e-9, rtol=0)


def test_bad_shapes_raise():
    with pytest.raises(ValueError, match="B, N, 3"):
        weighted_kabsch(torch.zeros(2, 5, 3), torch.zeros(2, 4, 3))


def test_lsq_head_fits_the_networks_own_correspondences():
    torch.manual_seed(0)
    cfg = DCLConfig.tiny(pose_head="lsq", refine_iters=0)
    net = DCLNet(cfg).eval()
    B, N = 2, cfg.n_obs
    po, co = 0.2 * torch.randn(B, N, 3), torch.rand(B, N, 3)
    pm, cm = 0.2 * torch.randn(B, cfg.n_model, 3), torch.rand(B, cfg.n_model, 3)
    with torch.no_grad():
        out = net(po, co, pm, cm)
    src = torch.cat([out["points_obs_in_object"], pm], dim=1)
    dst = torch.cat([po, out["points_model_in_camera"]], dim=1)
    w = torch.softmax(torch.cat([out["conf_obs"], out["conf_model"]], dim=1), dim=-1)
    R, t = weighted_kabsch(src, dst, w)
    torch.testing.assert_close(out["R"], R, atol=1e-6, rtol=0)
    torch.testing.assert_close(out["t_norm"], t, atol=1e-6, rtol=0)
