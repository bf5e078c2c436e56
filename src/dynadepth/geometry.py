"""Pure camera geometry on tensors, and its numpy twins (``np_*``, at the end). One convention for
everything (docs/architecture.md):

- Poses are ``world_from_cam`` 4x4 matrices [R | t]: X_world = R X_cam + t (the paper's Eq. 1).
- Depth is z-depth along the camera's optical axis; disparity is 1 / depth.
- Pixel (u, v) = (column, row); integer coordinates are pixel centres.
- Sampling at pixel positions goes through :func:`pixels_to_grid` (grid_sample, align_corners=True).

Shapes: a leading batch ``B`` is optional everywhere. Matrices are (B, 3, 3) / (B, 4, 4) or
unbatched (3, 3) / (4, 4); points are channels-last (B, ..., 3) or (..., 3).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor


def pixel_grid(height: int, width: int, *, dtype: torch.dtype = torch.float32,
               device: torch.device | str | None = None) -> Tensor:
    """Pixel-centre coordinates (H, W, 2) holding (u, v) = (column, row).

    >>> pixel_grid(2, 3)[1, 2].tolist()
    [2.0, 1.0]
    """
    v, u = torch.meshgrid(torch.arange(height, dtype=dtype, device=device),
                          torch.arange(width, dtype=dtype, device=device), indexing="ij")
    return torch.stack([u, v], dim=-1)


def apply_matrix(matrix: Tensor, vectors: Tensor) -> Tensor:
    """Multiply vectors (B, ..., n) [or (..., n)] by matrices (B, m, n) [or (m, n)] -> (B, ..., m)."""
    if matrix.dim() == 2:
        return torch.einsum("ij,...j->...i", matrix, vectors)
    if matrix.dim() != 3 or vectors.shape[0] != matrix.shape[0]:
        raise ValueError(f"matrix {tuple(matrix.shape)} and vectors {tuple(vectors.shape)} disagree on batch")
    return torch.einsum("bij,b...j->b...i", matrix, vectors)


def _expand_batch(x: Tensor, ndim_points: int) -> Tensor:
    """(B, k) -> (B, 1, ..., 1, k) broadcastable against points with ``ndim_points`` dims."""
    if x.dim() == 1:
        return x
    return x.reshape(x.shape[0], *([1] * (ndim_points - 2)), x.shape[-1])


def transform_points(transform: Tensor, points: Tensor) -> Tensor:
    """Apply rigid/affine 4x4 transforms (B, 4, 4) or (4, 4) to points (B, ..., 3) -> (B, ..., 3)."""
    rotation, translation = transform[..., :3, :3], transform[..., :3, 3]
    return apply_matrix(rotation, points) + _expand_batch(translation, points.dim())


def invert_pose(pose: Tensor) -> Tensor:
    """Invert rigid 4x4 transforms (B, 4, 4) or (4, 4) exactly (R^T, -R^T t)."""
    rotation_t = pose[..., :3, :3].transpose(-1, -2)
    translation = -(rotation_t @ pose[..., :3, 3:4])
    bottom = pose[..., 3:4, :]
    return torch.cat([torch.cat([rotation_t, translation], dim=-1), bottom], dim=-2)


def unproject_points(uv: Tensor, depth: Tensor, K: Tensor, world_from_cam: Tensor) -> Tensor:
    """World points of pixels: X = R (D K^-1 [u, v, 1]) + t.

    Args:
        uv: (B, ..., 2) pixel coordinates (or unbatched (..., 2)).
        depth: (B, ...) z-depth at those pixels.
        K: (B, 3, 3) or (3, 3) intrinsics.
        world_from_cam: (B, 4, 4) or (4, 4) poses.

    Returns:
        (B, ..., 3) world points.
    """
    ones = torch.ones_like(uv[..., :1])
    rays = apply_matrix(torch.linalg.inv(K), torch.cat([uv, ones], dim=-1))  # (B, ..., 3), z = 1
    return transform_points(world_from_cam, rays * depth.unsqueeze(-1))


def unproject(depth: Tensor, K: Tensor, world_from_cam: Tensor) -> Tensor:
    """World points of every pixel of depth maps (B, H, W) [or (H, W)] -> (B, H, W, 3)."""
    height, width = depth.shape[-2:]
    grid = pixel_grid(height, width, dtype=depth.dtype, device=depth.device)
    if depth.dim() == 3:
        grid = grid.expand(depth.shape[0], height, width, 2)
    return unproject_points(grid, depth, K, world_from_cam)


def project(points: Tensor, K: Tensor, world_from_cam: Tensor, eps: float = 1e-8) -> tuple[Tensor, Tensor]:
    """Project world points into cameras: M(X) = pi(K R^T (X - t)) (the paper's projection).

    Args:
        points: (B, ..., 3) world points.
        K: (B, 3, 3) or (3, 3) intrinsics.
        world_from_cam: (B, 4, 4) or (4, 4) poses.
        eps: |z| below this is clamped (sign kept) so that points on the camera plane give no inf.

    Returns:
        uv (B, ..., 2) pixel coordinates and z (B, ..., ) depth in the camera (negative: behind it).
    """
    cam_points = transform_points(invert_pose(world_from_cam), points)
    z = cam_points[..., 2]
    safe_z = torch.where(z.abs() < eps, torch.full_like(z, eps) * torch.where(z < 0, -1.0, 1.0), z)
    pixels = apply_matrix(K, cam_points / safe_z.unsqueeze(-1))
    return pixels[..., :2], z


def pixels_to_grid(uv: Tensor, height: int, width: int) -> Tensor:
    """Pixel coordinates -> grid_sample coordinates in [-1, 1] with align_corners=True.

    u_n = 2 u / (W - 1) - 1: pixel centre 0 maps to -1 and centre W - 1 to +1.
    """
    scale = uv.new_tensor([2.0 / max(width - 1, 1), 2.0 / max(height - 1, 1)])
    return uv * scale - 1.0


def backward_warp(image: Tensor, uv: Tensor, mode: str = "bilinear") -> tuple[Tensor, Tensor]:
    """Sample images at pixel positions: out[b, :, y, x] = image[b, :, uv[b, y, x, 1], uv[b, y, x, 0]].

    Args:
        image: (B, C, H, W) source images.
        uv: (B, H', W', 2) pixel coordinates in the source, e.g. x + flow.
        mode: "bilinear" or "nearest".

    Returns:
        sampled (B, C, H', W') and valid (B, H', W') bool: True where uv lies inside the image's
        pixel-centre hull [0, W - 1] x [0, H - 1] (where bilinear sampling needs no padding).
    """
    height, width = image.shape[-2:]
    grid = pixels_to_grid(uv, height, width)
    sampled = F.grid_sample(image, grid.to(image.dtype), mode=mode, padding_mode="border", align_corners=True)
    valid = (uv[..., 0] >= 0) & (uv[..., 0] <= width - 1) & (uv[..., 1] >= 0) & (uv[..., 1] <= height - 1)
    return sampled, valid


# -- numpy twins ---------------------------------------------------------------------------------
# The same conventions on numpy arrays (float64), for the pre-processing, the exports, the metrics and the
# apps. Points are channels-last (..., 3), pixels (..., 2); tests/test_geometry.py holds them to the torch
# functions above.


def np_pixel_rays(uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(..., 2) pixels -> (..., 3) camera-frame rays with unit z: K^-1 [u, v, 1]."""
    uv = np.asarray(uv, np.float64)
    return np.concatenate([uv, np.ones_like(uv[..., :1])], axis=-1) @ np.linalg.inv(K).T


def np_transform(transform: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(..., 3) points through a 4x4 rigid transform: R X + t."""
    return points @ transform[:3, :3].T + transform[:3, 3]


def np_unproject_points(uv: np.ndarray, depth: np.ndarray, K: np.ndarray, world_from_cam: np.ndarray) -> np.ndarray:
    """(..., 2) pixels at z-depth (...) -> (..., 3) world points: X = R (D K^-1 x~) + t."""
    return np_transform(world_from_cam, np_pixel_rays(uv, K) * np.asarray(depth, np.float64)[..., None])


def np_unproject(depth: np.ndarray, K: np.ndarray, world_from_cam: np.ndarray) -> np.ndarray:
    """(H, W) z-depth -> (H, W, 3) world coordinates of every pixel centre."""
    height, width = depth.shape
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    return np_unproject_points(np.stack([xs, ys], axis=-1), depth, K, world_from_cam)


def np_project(points: np.ndarray, K: np.ndarray, world_from_cam: np.ndarray,
               eps: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    """(..., 3) world points -> (..., 2) pixels and (...) z-depth in the camera (z clamped at ``eps`` for
    the division only)."""
    cam = np_transform(np.linalg.inv(world_from_cam), points)
    uvw = cam @ np.asarray(K, np.float64).T
    return uvw[..., :2] / np.maximum(uvw[..., 2:3], eps), cam[..., 2]


def resize_intrinsics(K: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """Intrinsics (..., 3, 3) of the same images resized by (sx, sy), pixel centres kept aligned:
    f' = s f, c' = (c + 0.5) s - 0.5 (integer coordinates are pixel centres)."""
    K = np.array(K, np.float64)
    K[..., 0, 0] *= sx
    K[..., 1, 1] *= sy
    K[..., 0, 2] = (K[..., 0, 2] + 0.5) * sx - 0.5
    K[..., 1, 2] = (K[..., 1, 2] + 0.5) * sy - 0.5
    return K


def resize_pixels(uv: np.ndarray, sx: float, sy: float) -> np.ndarray:
    """(..., 2) pixel coordinates in the same images resized by (sx, sy), pixel centres kept aligned:
    u' = (u + 0.5) s - 0.5 (as :func:`resize_intrinsics`)."""
    return (uv + 0.5) * np.array([sx, sy]) - 0.5
