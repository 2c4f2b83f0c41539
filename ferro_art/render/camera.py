"""Pinhole camera (numpy): look-at basis and the automatic 3/4 view of the container."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# Direction from the target towards the automatic camera: in front (-y), a little to the left
# (-x) and above, so the pool is seen at about 35 degrees elevation, a classic product shot.
AUTO_VIEW = np.array([-0.55, -1.0, 0.85])


@dataclass(frozen=True)
class Camera:
    position: np.ndarray
    target: np.ndarray
    fov_deg: float
    width: int
    height: int
    up: tuple = (0.0, 0.0, 1.0)

    def basis(self):
        """(forward, right, up) unit vectors; right x up = -forward (right-handed, z up)."""
        f = np.asarray(self.target, float) - np.asarray(self.position, float)
        f /= np.linalg.norm(f)
        r = np.cross(f, np.asarray(self.up, float))
        if np.linalg.norm(r) < 1e-8:  # looking straight up/down: any right vector will do
            r = np.cross(f, np.array([0.0, 1.0, 0.0]))
        r /= np.linalg.norm(r)
        u = np.cross(r, f)
        return f, r, u

    def tan_half(self) -> float:
        return math.tan(math.radians(self.fov_deg) / 2.0)

    def ray(self, px: float, py: float):
        """Origin and unit direction through pixel coordinates (px right, py down, centres at +0.5)."""
        f, r, u = self.basis()
        th = self.tan_half()
        aspect = self.width / self.height
        sx = (2.0 * px / self.width - 1.0) * th * aspect
        sy = (1.0 - 2.0 * py / self.height) * th
        d = f + sx * r + sy * u
        return np.asarray(self.position, float), d / np.linalg.norm(d)

    def project(self, p):
        """Pixel coordinates (px, py) of world point p (numpy twin of the kernel's ray setup)."""
        f, r, u = self.basis()
        q = np.asarray(p, float) - np.asarray(self.position, float)
        z = q @ f
        th = self.tan_half()
        aspect = self.width / self.height
        sx = (q @ r) / z / (th * aspect)
        sy = (q @ u) / z / th
        return (sx + 1.0) * 0.5 * self.width, (1.0 - sy) * 0.5 * self.height


def auto_camera(container_size, target, fov_deg: float, width: int, height: int, position=None) -> Camera:
    """A camera looking at ``target``; position None -> 3/4 view framing the whole container.

    The distance is chosen so a sphere around the target through the farthest corner of the
    container's lower half fits the smaller of the two fields of view.
    """
    size = np.asarray(container_size, float)
    target = np.asarray(target, float)
    if position is None:
        # frame the lower half of the box (where the fluid lies): the empty top of the glass
        # may leave the frame, the pool should not be tiny
        corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 0.5)], float) * size
        radius = np.max(np.linalg.norm(corners - target, axis=1))
        th = math.tan(math.radians(fov_deg) / 2.0)
        th_min = min(th, th * width / height)
        dist = radius / math.sin(math.atan(th_min))
        d = AUTO_VIEW / np.linalg.norm(AUTO_VIEW)
        position = target + dist * d
    return Camera(np.asarray(position, float), target, float(fov_deg), int(width), int(height))
