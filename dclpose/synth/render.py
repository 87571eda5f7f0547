"""pybullet's CPU renderer (ER_TINY_RENDERER) as an OpenCV-convention RGB-D camera.

The facts that make the ground truth right (measured to 0.3 mm back-projection error):
- pybullet's depth buffer is non-linear: z_m = far * near / (far - (far - near) * zbuf);
- its vertical field of view fixes both focal lengths: fx = fy = H / (2 tan(fov_v / 2));
- the tiny renderer samples pixel (u, v) half a pixel off the image centre's convention:
  cx = W/2, cy = H/2 - 1 in OpenCV pixel-centre coordinates. Measured on a rendered plane
  (tests/test_render.py): this K gives 0.004 mm mean depth error, while the symmetric
  cx = W/2 - 0.5, cy = H/2 - 0.5 leaves a sub-pixel shift worth 1.6 mm at 320 x 240;
- the view matrix is column-major OpenGL (camera looks down -z, y up): flip y and z for OpenCV.

A principal point off that centre (`PinholeCamera.pp_shift_px`, whole pixels) is rendered as a
window of a larger image: the camera renders (W + 2|sx|) x (H + 2|sy|) pixels at the same focal
length and keeps the W x H window whose principal point lands at (W/2 + sx, H/2 - 1 + sy), so the
measured convention above still holds exactly (tests/test_synth_splits.py checks it on a plane).
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pybullet as p

GL_TO_CV = np.diag([1.0, -1.0, -1.0])


@dataclass(frozen=True)
class PinholeCamera:
    """An OpenCV-convention camera placed in the pybullet world.

    Attributes:
        width, height: image size in pixels.
        fov_v_deg: vertical field of view in degrees.
        R_w2c, t_w2c_m: world -> camera rotation and translation (metres), X_c = R X_w + t.
        near_m, far_m: clipping planes in metres.
        pp_shift_px: (sx, sy) whole-pixel shift of the principal point from the tiny renderer's
            (W/2, H/2 - 1); rendered as an off-centre window of a larger image.
    """

    width: int
    height: int
    fov_v_deg: float
    R_w2c: np.ndarray
    t_w2c_m: np.ndarray
    near_m: float = 0.05
    far_m: float = 4.0
    pp_shift_px: tuple[int, int] = (0, 0)

    @property
    def focal_px(self) -> float:
        """fx = fy in pixels, fixed by the vertical field of view of the W x H image."""
        return self.height / (2.0 * np.tan(np.deg2rad(self.fov_v_deg) / 2.0))

    @property
    def K(self) -> np.ndarray:
        """Returns the (3, 3) intrinsics matching pybullet's projection."""
        f = self.focal_px
        sx, sy = self.pp_shift_px
        return np.array([[f, 0.0, self.width / 2.0 + sx], [0.0, f, self.height / 2.0 - 1.0 + sy], [0.0, 0.0, 1.0]])

    def render_window(self) -> tuple[PinholeCamera, int, int]:
        """Returns (centred camera to render, x0, y0): crop [y0:y0+H, x0:x0+W] of its image is this one's.

        The larger camera keeps the focal length; its principal point is (Wb/2, Hb/2 - 1), so the
        window at x0 = |sx| - sx, y0 = |sy| - sy has it at (W/2 + sx, H/2 - 1 + sy).
        """
        sx, sy = (int(v) for v in self.pp_shift_px)
        if sx == 0 and sy == 0:
            return self, 0, 0
        Wb, Hb = self.width + 2 * abs(sx), self.height + 2 * abs(sy)
        fov_b = float(np.rad2deg(2.0 * np.arctan(Hb / (2.0 * self.focal_px))))
        big = replace(self, width=Wb, height=Hb, fov_v_deg=fov_b, pp_shift_px=(0, 0))
        return big, abs(sx) - sx, abs(sy) - sy

    def view_matrix_gl(self) -> list[float]:
        """Returns pybullet's 16-float column-major view matrix (world -> OpenGL camera)."""
        T = np.eye(4)
        T[:3, :3] = GL_TO_CV @ self.R_w2c
        T[:3, 3] = GL_TO_CV @ self.t_w2c_m
        return T.T.reshape(-1).tolist()

    def projection_matrix_gl(self) -> list[float]:
        """Returns pybullet's 16-float projection matrix for this camera."""
        return p.computeProjectionMatrixFOV(self.fov_v_deg, self.width / self.height, self.near_m, self.far_m)


def look_at(eye_m: np.ndarray, target_m: np.ndarray, up: np.ndarray | tuple[float, float, float] = (0.0, 0.0, 1.0)):
    """Returns (R_w2c, t_w2c_m) of an OpenCV camera at eye looking at target (z forward, y down)."""
    eye_m, target_m, up = (np.asarray(a, np.float64) for a in (eye_m, target_m, up))
    z = target_m - eye_m
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-8:  # looking straight along `up`: pick any perpendicular
        x = np.cross(z, (1.0, 0.0, 0.0))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    R_c2w = np.stack([x, y, z], axis=1)
    R_w2c = R_c2w.T
    return R_w2c, -R_w2c @ eye_m


@dataclass(frozen=True)
class Light:
    """Directional light settings for the tiny renderer."""

    direction: tuple[float, float, float] = (1.0, 1.0, 2.0)
    color: tuple[float, float, float] = (1.0, 1.0, 1.0)
    ambient: float = 0.6
    diffuse: float = 0.35
    specular: float = 0.05
    shadow: bool = True


def render(camera: PinholeCamera, light: Light, client: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Returns (rgb (H, W, 3) uint8, depth_m (H, W) float64 with 0 = background, seg (H, W) int)."""
    big, x0, y0 = camera.render_window()
    if big is not camera:
        rgb, depth_m, seg = render(big, light, client)
        win = np.s_[y0 : y0 + camera.height, x0 : x0 + camera.width]
        return rgb[win].copy(), depth_m[win].copy(), seg[win].copy()
    _, _, rgba, zbuf, seg = p.getCameraImage(
        camera.width,
        camera.height,
        viewMatrix=camera.view_matrix_gl(),
        projectionMatrix=camera.projection_matrix_gl(),
        renderer=p.ER_TINY_RENDERER,
        lightDirection=list(light.direction),
        lightColor=list(light.color),
        lightAmbientCoeff=light.ambient,
        lightDiffuseCoeff=light.diffuse,
        lightSpecularCoeff=light.specular,
        shadow=int(light.shadow),
        physicsClientId=client,
    )
    H, W = camera.height, camera.width
    rgb = np.asarray(rgba, dtype=np.uint8).reshape(H, W, 4)[:, :, :3].copy()
    zbuf = np.asarray(zbuf, dtype=np.float64).reshape(H, W)
    near, far = camera.near_m, camera.far_m
    depth_m = far * near / (far - (far - near) * zbuf)
    seg = np.asarray(seg, dtype=np.int64).reshape(H, W)
    depth_m[(zbuf >= 1.0) | (seg < 0)] = 0.0
    return rgb, depth_m, seg
