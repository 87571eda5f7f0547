"""dclpose.core: the torch-free core shared by training, export, the service and the clients.

Everything the serving path needs lives here and imports only numpy and Pillow: camera geometry,
rotations, the crop -> network-input preprocessing, image and BOP I/O, mesh geometry and metrics.
OpenCV and scipy (the ``cv`` extra) are optional: ``draw`` needs OpenCV; ``imageio`` encodes with
it and ``metrics`` uses scipy's cKDTree where they are installed (same arrays, same distances).

Conventions (written once, used everywhere):

- Units: metres and radians inside the code. BOP files store millimetres (``cam_t_m2c``, model
  vertices, ``diameter``, ``symmetries_*`` offsets); the BOP readers/writers convert, nothing else.
  Angles reported to people are in degrees and their names end in ``_deg``.
- Poses map object -> camera: ``X_cam = R @ X_obj + t`` (BOP ``cam_R_m2c``, ``cam_t_m2c``).
  R is flattened row-major.
- Quaternions are (w, x, y, z) and the order is in the name (``quat_wxyz``); ``w >= 0`` on output.
- The 6D rotation representation (Zhou et al. 2019) is the first two *columns* of R, stacked
  ``[R[:, 0], R[:, 1]]``; Gram-Schmidt recovers the third.
- Intrinsics K are 3x3 (fx, 0, cx; 0, fy, cy; 0, 0, 1) with pixel centres at integer
  coordinates (OpenCV / BOP). A crop whose top-left pixel is (x0, y0) in the full image has
  ``cx' = cx - x0``, ``cy' = cy - y0``.
- Depth: BOP ``depth_png * depth_scale`` is millimetres; 0 means "no measurement".
- Images are HxWx3 uint8 RGB (not BGR), masks HxW bool.
- Batched functions take leading batch dimensions ``(..., 3, 3)``.
"""

__version__ = "0.1.0"
