"""model.losses and model.geometry against numpy / scipy references (float64 throughout)."""

import math

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from dclpose.core import rotations as np_rot
from dclpose.core.metrics import add_m, adds_m
from dclpose.model.config import DCLConfig
from dclpose.model.geometry import (
    geodesic_angle,
    inverse_transform_points,
    matrix_to_rotation_6d,
    rotation_6d_to_matrix,
    transform_points,
)
from dclpose.model.losses import dcl_loss

CFG = DCLConfig.tiny()
TOL = dict(atol=1e-9, rtol=0)  # float64 references
F64 = torch.float64
EYE = torch.eye(3, dtype=F64)
TURN_X = torch.diag(torch.tensor([1.0, -1.0, -1.0], dtype=F64))  # 180 degrees about x
TURN_Y = torch.diag(torch.tensor([-1.0, 1.0, -1.0], dtype=F64))  # 180 degrees about y


def rand_rot(n, seed):
    return torch.from_numpy(Rotation.random(n, random_state=seed).as_matrix())


def rot_z(angle):
    c, s = math.cos(angle), math.sin(angle)
    return torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=F64)


def ring_model(n_theta=16):
    """Points on three rings about z at angles 2 pi j / n_theta: exactly invariant under those turns."""
    th = 2 * np.pi * np.arange(n_theta) / n_theta
    rings = [
        np.stack([r * np.cos(th), r * np.sin(th), np.full_like(th, z)], 1)
        for r, z in ((0.3, -0.2), (0.2, 0.0), (0.35, 0.25))
    ]
    return torch.from_numpy(np.concatenate(rings))


def np_add(R, t, R_gt, t_gt, points, b=None):
    """dclpose.core's numpy ADD of sample b (or of unbatched tensors)."""
    pick = (lambda x: x[b].numpy()) if b is not None else (lambda x: x.numpy())
    return add_m(pick(R), pick(t), pick(R_gt), pick(t_gt), pick(points))


def make_out(R, t, p_xo=None, p_yc=None, logit_obs=None, logit_model=None, R_more=(), t_more=()):
    return {
        "R_iters": torch.stack([R, *R_more], 1),
        "t_iters": torch.stack([t, *t_more], 1),
        "points_obs_in_object": p_xo,
        "points_model_in_camera": p_yc,
        "conf_obs_logit": logit_obs,
        "conf_model_logit": logit_model,
    }


def problem(B=2, N_X=20, N_Y=30, seed=0, model=None):
    """Random GT / predicted poses, points and FDA outputs (normalised units, float64)."""
    g = torch.Generator().manual_seed(seed)
    if model is None:
        pm = torch.rand(B, N_Y, 3, generator=g, dtype=F64) - 0.5
    else:
        pm = model.unsqueeze(0).expand(B, -1, -1).clone()
    N_Y = pm.shape[1]
    R_gt, R = rand_rot(B, seed), rand_rot(B, seed + 100)
    t_gt, t = (0.1 * torch.randn(B, 3, generator=g, dtype=F64) for _ in range(2))
    po = transform_points(pm[:, :N_X], R_gt, t_gt) + 0.01 * torch.randn(B, N_X, 3, generator=g, dtype=F64)
    p_xo = inverse_transform_points(po, R_gt, t_gt) + 0.05 * torch.randn(B, N_X, 3, generator=g, dtype=F64)
    p_yc = transform_points(pm, R_gt, t_gt) + 0.05 * torch.randn(B, N_Y, 3, generator=g, dtype=F64)
    lo, lm = torch.randn(B, N_X, generator=g, dtype=F64), torch.randn(B, N_Y, generator=g, dtype=F64)
    return dict(po=po, pm=pm, R_gt=R_gt, t_gt=t_gt, R=R, t=t, p_xo=p_xo, p_yc=p_yc, lo=lo, lm=lm)


# ----------------------------------------------------------------------------- geometry
def test_rotation_6d_matches_numpy_and_round_trips():
    d6 = torch.randn(50, 6, dtype=F64)
    R = rotation_6d_to_matrix(d6)
    np.testing.assert_allclose(R.numpy(), np_rot.rotation_6d_to_matrix(d6.numpy()), atol=1e-12)
    np.testing.assert_allclose(matrix_to_rotation_6d(R).numpy(), np_rot.matrix_to_rotation_6d(R.numpy()), atol=1e-12)
    # round trip, including 180 degree turns about the axes
    Rs = torch.cat([rand_rot(20, 1), torch.stack([TURN_X, TURN_Y, EYE])])
    torch.testing.assert_close(rotation_6d_to_matrix(matrix_to_rotation_6d(Rs)), Rs, atol=1e-12, rtol=0)
    torch.testing.assert_close(R @ R.transpose(1, 2), EYE.expand(50, 3, 3), atol=1e-12, rtol=0)
    torch.testing.assert_close(torch.det(R), torch.ones(50, dtype=F64), atol=1e-12, rtol=0)
    with pytest.raises(ValueError, match="6"):
        rotation_6d_to_matrix(torch.zeros(2, 5))


def test_transform_points_and_geodesic_angle():
    R, t = rand_rot(3, 2), torch.randn(3, 3, dtype=F64)
    p = torch.randn(3, 7, 3, dtype=F64)
    ref = np.einsum("bij,bnj->bni", R.numpy(), p.numpy()) + t.numpy()[:, None]
    np.testing.assert_allclose(transform_points(p, R, t).numpy(), ref, atol=1e-12)
    torch.testing.assert_close(inverse_transform_points(transform_points(p, R, t), R, t), p, atol=1e-12, rtol=0)
    R2 = torch.cat([rand_rot(5, 3), torch.stack([TURN_X, EYE])])
    R1 = EYE.expand_as(R2)
    ref = Rotation.from_matrix(R2.numpy()).magnitude()  # independent of the trace formula
    np.testing.assert_allclose(geodesic_angle(R1, R2).numpy(), ref, atol=1e-6)
    ref_deg = np_rot.geodesic_angle_deg(R1.numpy(), R2.numpy())
    np.testing.assert_allclose(geodesic_angle(R1, R2).numpy(), np.radians(ref_deg), atol=1e-12)


# ----------------------------------------------------------------------------- losses
def test_pose_loss_is_add_and_metres_reporting():
    P = problem()
    scale_m = torch.tensor([0.1, 0.25], dtype=F64)
    L = dcl_loss(make_out(P["R"], P["t"]), P["po"], P["pm"], P["R_gt"], P["t_gt"], CFG, scale_m=scale_m)
    add = [np_add(P["R"], P["t"], P["R_gt"], P["t_gt"], P["pm"], b) for b in range(2)]
    np.testing.assert_allclose(float(L["pose"]), np.mean(add), **TOL)
    add_metres = [
        np_add(P["R"], s * P["t"], P["R_gt"], s * P["t_gt"], s * P["pm"], b) for b, s in enumerate(scale_m.tolist())
    ]
    np.testing.assert_allclose(float(L["pose_m"]), np.mean(add_metres), **TOL)
    np.testing.assert_allclose(float(L["loss"]), CFG.w_pose * np.mean(add), **TOL)  # no FDA outputs here


def test_reconstruction_and_confidence_terms_match_the_paper():
    P = problem()
    out = make_out(P["R"], P["t"], P["p_xo"], P["p_yc"], P["lo"], P["lm"])
    L = dcl_loss(out, P["po"], P["pm"], P["R_gt"], P["t_gt"], CFG)
    n = {k: v.numpy() for k, v in P.items()}
    R_gt, t_gt, R, t = n["R_gt"], n["t_gt"][:, None], n["R"], n["t"][:, None]

    def to_obj(X, R_, t_):  # R^T (x - t) for row vectors
        return np.einsum("bnj,bji->bni", X - t_, R_)

    def to_cam(Y, R_, t_):
        return np.einsum("bij,bnj->bni", R_, Y) + t_

    p2p = np.linalg.norm(n["p_xo"] - to_obj(n["po"], R_gt, t_gt), axis=-1).mean()
    c2c = np.linalg.norm(n["p_yc"] - to_cam(n["pm"], R_gt, t_gt), axis=-1).mean()
    d = np.concatenate(
        [
            np.linalg.norm(n["p_xo"] - to_obj(n["po"], R, t), axis=-1),
            np.linalg.norm(n["p_yc"] - to_cam(n["pm"], R, t), axis=-1),
        ],
        axis=1,
    )
    s = 1 / (1 + np.exp(-np.concatenate([n["lo"], n["lm"]], axis=1)))
    conf = (d * s - CFG.conf_w * np.log(s)).mean()
    pose = np.linalg.norm(to_cam(n["pm"], R, t) - to_cam(n["pm"], R_gt, t_gt), axis=-1).mean()
    for k, v in dict(p2p=p2p, c2c=c2c, conf=conf, pose=pose).items():
        np.testing.assert_allclose(float(L[k]), v, **TOL, err_msg=k)
    total = CFG.w_p2p * p2p + CFG.w_c2c * c2c + CFG.w_pose * pose + CFG.w_conf * conf
    np.testing.assert_allclose(float(L["loss"]), total, **TOL)


def test_confidence_loss_trains_confidences_only():
    P = problem()
    p_xo, lo = P["p_xo"].clone().requires_grad_(), P["lo"].clone().requires_grad_()
    R = P["R"].clone().requires_grad_()
    L = dcl_loss(make_out(R, P["t"], p_xo, None, lo, None), P["po"], P["pm"], P["R_gt"], P["t_gt"], CFG)
    g_p, g_R = torch.autograd.grad(L["conf"], (p_xo, R), allow_unused=True)
    assert g_p is None and g_R is None
    (g_lo,) = torch.autograd.grad(L["conf"], (lo,))
    assert g_lo.abs().sum() > 0


def test_refine_loss_is_mean_add_of_iterations():
    P = problem()
    R1, R2 = rand_rot(2, 7), rand_rot(2, 8)
    t1, t2 = P["t"] + 0.01, P["t"] - 0.02
    out = make_out(P["R"], P["t"], R_more=(R1, R2), t_more=(t1, t2))
    L = dcl_loss(out, P["po"], P["pm"], P["R_gt"], P["t_gt"], CFG, scale_m=torch.ones(2, dtype=F64))
    adds = [[np_add(Rk, tk, P["R_gt"], P["t_gt"], P["pm"], b) for b in range(2)] for Rk, tk in ((R1, t1), (R2, t2))]
    np.testing.assert_allclose(float(L["refine"]), np.mean(adds), **TOL)
    np.testing.assert_allclose(float(L["final_pose_m"]), np.mean(adds[1]), **TOL)


def test_symmetric_pose_loss_is_adds():
    P = problem()
    sym = torch.tensor([True, False])
    L = dcl_loss(make_out(P["R"], P["t"]), P["po"], P["pm"], P["R_gt"], P["t_gt"], CFG, sym_continuous=sym)
    n = {k: v.numpy() for k, v in P.items()}
    ref = [
        adds_m(n["R"][0], n["t"][0], n["R_gt"][0], n["t_gt"][0], n["pm"][0]),
        add_m(n["R"][1], n["t"][1], n["R_gt"][1], n["t_gt"][1], n["pm"][1]),
    ]
    np.testing.assert_allclose(float(L["pose"]), np.mean(ref), **TOL)


def test_symmetric_losses_unchanged_under_the_objects_symmetry():
    P = problem(model=ring_model(16), N_X=24)
    out = make_out(P["R"], P["t"], P["p_xo"], P["p_yc"], P["lo"], P["lm"])
    args = (P["po"], P["pm"])
    sym = torch.tensor([True, True])
    base = dcl_loss(out, *args, P["R_gt"], P["t_gt"], CFG, sym_continuous=sym)
    for k in (1, 5, 11):  # GT turned about the object's symmetry axis (object z) by 2 pi k / 16
        R_gt_turned = P["R_gt"] @ rot_z(2 * math.pi * k / 16)
        turned = dcl_loss(out, *args, R_gt_turned, P["t_gt"], CFG, sym_continuous=sym)
        for name in ("pose", "p2p", "c2c", "conf", "loss"):
            np.testing.assert_allclose(float(turned[name]), float(base[name]), atol=1e-9, err_msg=name)
        plain = dcl_loss(out, *args, R_gt_turned, P["t_gt"], CFG)  # without the flag it does change
        assert abs(float(plain["p2p"]) - float(dcl_loss(out, *args, P["R_gt"], P["t_gt"], CFG)["p2p"])) > 1e-2


def test_discrete_symmetries_take_the_minimum():
    P = problem(seed=3)
    B = 2
    flip = rot_z(math.pi)
    t_flip = torch.tensor([0.02, -0.01, 0.0], dtype=F64)  # symmetry with an offset
    R_sym = torch.stack([EYE, flip, EYE]).expand(B, 3, 3, 3)  # padded by repeating the identity
    t_sym = torch.stack([torch.zeros(3, dtype=F64), t_flip, torch.zeros(3, dtype=F64)]).expand(B, 3, 3)
    # prediction close to the flipped GT for sample 0, to the GT for sample 1
    R_alt = P["R_gt"] @ flip
    t_alt = (P["R_gt"] @ t_flip) + P["t_gt"]
    R_pred = torch.stack([R_alt[0] @ rot_z(0.05), P["R_gt"][1] @ rot_z(-0.05)])
    t_pred = torch.stack([t_alt[0] + 0.01, P["t_gt"][1] - 0.01])
    out = make_out(R_pred, t_pred, P["p_xo"], P["p_yc"], P["lo"], P["lm"])
    L = dcl_loss(out, P["po"], P["pm"], P["R_gt"], P["t_gt"], CFG, R_sym=R_sym, t_sym_norm=t_sym)
    per_sample = []
    for b in range(B):
        R_cand = P["R_gt"][b] @ R_sym[b]  # (S, 3, 3)
        t_cand = (P["R_gt"][b] @ t_sym[b].T).T + P["t_gt"][b]  # (S, 3)
        per_sample.append(min(np_add(R_pred[b], t_pred[b], R_cand[s], t_cand[s], P["pm"][b]) for s in range(3)))
    np.testing.assert_allclose(float(L["pose"]), np.mean(per_sample), **TOL)
    # sample 0 uses the flipped GT for the reconstructions
    target0 = inverse_transform_points(P["po"][:1], R_alt[:1], t_alt[:1])
    target1 = inverse_transform_points(P["po"][1:], P["R_gt"][1:], P["t_gt"][1:])
    p2p = torch.cat([(P["p_xo"][:1] - target0).norm(dim=-1), (P["p_xo"][1:] - target1).norm(dim=-1)]).mean()
    np.testing.assert_allclose(float(L["p2p"]), float(p2p), **TOL)
    # the loss does not care which of the equivalent GT poses it is given ({I, S} is a group: S o S = I)
    L_alt = dcl_loss(out, P["po"], P["pm"], R_alt, t_alt, CFG, R_sym=R_sym, t_sym_norm=t_sym)
    for name in ("pose", "p2p", "c2c", "conf", "loss"):
        np.testing.assert_allclose(float(L_alt[name]), float(L[name]), atol=1e-9, err_msg=name)
    # padding by repeating the identity changes nothing
    L_pad = dcl_loss(out, P["po"], P["pm"], P["R_gt"], P["t_gt"], CFG, R_sym=R_sym[:, :2], t_sym_norm=t_sym[:, :2])
    for name in ("pose", "p2p", "c2c", "conf", "loss"):
        np.testing.assert_allclose(float(L_pad[name]), float(L[name]), atol=1e-12, err_msg=name)
