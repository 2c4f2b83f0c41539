"""USD export for Blender and Houdini (issue 12, item 4): one ``.usdc`` per render.

``/ferro/fluid`` is the fluid surface as a time-sampled mesh, spikes included as the ray marcher
draws them: the implicit function F of the last rendered frame (``Renderer.field_at``) sampled
on the surface grid's nodes, padded by a layer of air so the mesh closes along the glass, and
extracted by surface nets (``io/export.py``), vertices clamped into the container. It is closed
and faces outwards (the fluid inside). ``/ferro/magnet_<i>`` are Xforms with time-sampled
translate and orient (the magnet's axis is the local +z), their strength as a time-sampled
``ferro:strength`` attribute and their on/off as visibility. Metres (``metersPerUnit`` 1), z up,
the scene's frame rate; frame k is time code k. Needs ``usd-core`` (``pip install ferro-art[usd]``).
"""
from __future__ import annotations

import math

import numpy as np

from .export import surface_nets

CHUNK = 262_144  # points per field_at call (bounded memory)


def fluid_mesh(renderer):
    """(vertices (V, 3) m, triangles (T, 3)) of the rendered surface F = 0, spikes included, closed."""
    surf = renderer.surface
    n = np.array(surf.shape)
    dx = np.asarray(surf.dx, float)
    axes = [np.arange(n[a]) * dx[a] for a in range(3)]
    g = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
    f = np.concatenate([renderer.field_at(g[i:i + CHUNK]) for i in range(0, len(g), CHUNK)]).reshape(tuple(n))
    pad = np.full(tuple(n + 2), -1.0)  # air around the box: the surface closes along the walls
    pad[1:-1, 1:-1, 1:-1] = f
    verts, tris = surface_nets(pad, dx, iso=0.0)
    verts = np.clip(verts - dx, 0.0, np.asarray(surf.size, float))  # padded node 0 is at -dx
    return verts, tris


def _orient(direction):
    """Unit quaternion (w, x, y, z) turning +z onto direction."""
    d = np.asarray(direction, float)
    d = d / max(np.linalg.norm(d), 1e-12)
    z = np.array([0.0, 0.0, 1.0])
    c = float(np.dot(z, d))
    if c < -1.0 + 1e-9:
        return (0.0, 1.0, 0.0, 0.0)  # half a turn about x
    axis = np.cross(z, d)
    w = math.sqrt(max(0.0, (1.0 + c) / 2.0))
    s = 1.0 / (2.0 * w)
    return (w, axis[0] * s, axis[1] * s, axis[2] * s)


class UsdWriter:
    """Collects frames (``add_frame``) and writes the stage at ``close`` (also after an
    interrupted render: what was collected is written)."""

    def __init__(self, path, fps: float, n_magnets: int):
        try:
            from pxr import Sdf, Usd, UsdGeom
        except ImportError:
            raise RuntimeError("USD export needs usd-core: pip install ferro-art[usd]") from None
        self._Sdf, self._Usd, self._UsdGeom = Sdf, Usd, UsdGeom
        self.path = str(path)
        self.stage = Usd.Stage.CreateNew(self.path)
        UsdGeom.SetStageMetersPerUnit(self.stage, 1.0)
        UsdGeom.SetStageUpAxis(self.stage, UsdGeom.Tokens.z)
        self.stage.SetTimeCodesPerSecond(float(fps))
        self.stage.SetFramesPerSecond(float(fps))
        self.stage.SetStartTimeCode(0)
        root = UsdGeom.Xform.Define(self.stage, "/ferro")
        self.stage.SetDefaultPrim(root.GetPrim())
        self.mesh = UsdGeom.Mesh.Define(self.stage, "/ferro/fluid")
        self.mesh.CreateSubdivisionSchemeAttr().Set(UsdGeom.Tokens.none)
        self.mesh.CreateOrientationAttr().Set(UsdGeom.Tokens.rightHanded)
        self.magnets = []
        for i in range(n_magnets):
            xf = UsdGeom.Xform.Define(self.stage, f"/ferro/magnet_{i}")
            t = xf.AddTranslateOp()
            o = xf.AddOrientOp(UsdGeom.XformOp.PrecisionDouble)
            s = xf.GetPrim().CreateAttribute("ferro:strength", Sdf.ValueTypeNames.Double)
            self.magnets.append((xf, t, o, s))
        self.frames = 0

    def add_frame(self, k: int, verts, tris, magnet_states=()) -> None:
        from pxr import Gf, Vt

        v = np.asarray(verts, np.float32)
        t = np.asarray(tris, np.int32)
        self.mesh.GetPointsAttr().Set(Vt.Vec3fArray.FromNumpy(v), k)
        self.mesh.GetFaceVertexCountsAttr().Set(Vt.IntArray.FromNumpy(np.full(len(t), 3, np.int32)), k)
        self.mesh.GetFaceVertexIndicesAttr().Set(Vt.IntArray.FromNumpy(t.reshape(-1)), k)
        if len(v):
            self.mesh.GetExtentAttr().Set(Vt.Vec3fArray([Gf.Vec3f(*v.min(0).tolist()), Gf.Vec3f(*v.max(0).tolist())]), k)
        for (xf, top, oop, sattr), m in zip(self.magnets, magnet_states):
            top.Set(Gf.Vec3d(*[float(c) for c in m.position]), k)
            w, x, y, z = _orient(m.direction)
            oop.Set(Gf.Quatd(w, x, y, z), k)
            sattr.Set(float(m.strength), k)
            xf.GetVisibilityAttr().Set(self._UsdGeom.Tokens.inherited if m.on else self._UsdGeom.Tokens.invisible, k)
        self.frames = max(self.frames, k + 1)

    def close(self) -> None:
        if self.stage is None:
            return
        self.stage.SetEndTimeCode(max(self.frames - 1, 0))
        self.stage.GetRootLayer().Save()
        self.stage = None
