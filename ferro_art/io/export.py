"""Per-frame geometry export for Blender/Houdini: the fluid surface as an OBJ mesh.

The mesh is the level set phi = 1/2 of the renderer's smoothed fluid-fraction grid, extracted by
surface nets (one vertex per cell that the surface crosses, at the mean of its edge crossings;
one quad per crossed grid edge, joining the four cells around it). Quads are split into
triangles and oriented with the fluid inside. The procedural spikes are not in the mesh (they
exist only at ray-march time); the particles go out as PLY (run/offline.write_ply).
"""
from pathlib import Path

import numpy as np

# the 12 cell edges as (corner a, corner b), corners numbered by bits (x, y, z)
_CORNERS = np.array([[(c >> 0) & 1, (c >> 1) & 1, (c >> 2) & 1] for c in range(8)])
_EDGES = [(a, b) for a in range(8) for b in range(a + 1, 8) if np.abs(_CORNERS[a] - _CORNERS[b]).sum() == 1]


def surface_nets(phi: np.ndarray, dx, iso: float = 0.5):
    """(vertices (V,3) in m, triangles (T,3) int) of the surface phi = iso; nodes at i * dx."""
    phi = np.asarray(phi, np.float64)
    dx = np.asarray(dx, np.float64)
    inside = phi > iso
    nc = np.array(phi.shape) - 1
    # cells with corners on both sides
    cidx = np.stack(np.meshgrid(*[np.arange(n) for n in nc], indexing="ij"), -1).reshape(-1, 3)
    corner_vals = np.stack([phi[tuple((cidx + _CORNERS[c]).T)] for c in range(8)], 1)  # (C, 8)
    cin = corner_vals > iso
    active = cin.any(1) & ~cin.all(1)
    cidx, corner_vals, cin = cidx[active], corner_vals[active], cin[active]
    acc = np.zeros((len(cidx), 3))
    cnt = np.zeros(len(cidx))
    for a, b in _EDGES:
        va, vb = corner_vals[:, a], corner_vals[:, b]
        cross = cin[:, a] != cin[:, b]
        t = np.where(cross, (iso - va) / np.where(cross, vb - va, 1.0), 0.0)
        p = _CORNERS[a] + t[:, None] * (_CORNERS[b] - _CORNERS[a])
        acc += np.where(cross[:, None], p, 0.0)
        cnt += cross
    verts = (cidx + acc / cnt[:, None]) * dx
    vid = -np.ones(tuple(nc), np.int64)
    vid[tuple(cidx.T)] = np.arange(len(cidx))
    tris = []
    # a grid edge along axis a from node p crossed by the surface -> quad of the 4 cells sharing it
    for a in range(3):
        b, c = [d for d in range(3) if d != a]
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[a], hi[a] = slice(0, -1), slice(1, None)
        crossed = inside[tuple(lo)] != inside[tuple(hi)]
        # the four cells around the edge exist only for nodes 1 .. n-2 along b and c
        for d in (b, c):
            crossed[(slice(None),) * d + (0,)] = False
            crossed[(slice(None),) * d + (-1,)] = False
        e = np.argwhere(crossed)
        if not len(e):
            continue
        def cell(db, dc, e=e, b=b, c=c):
            q = e.copy()
            q[:, b] -= db
            q[:, c] -= dc
            return vid[tuple(q.T)]
        v00, v10, v11, v01 = cell(1, 1), cell(0, 1), cell(0, 0), cell(1, 0)
        ok = (v00 >= 0) & (v10 >= 0) & (v11 >= 0) & (v01 >= 0)
        v00, v10, v11, v01 = v00[ok], v10[ok], v11[ok], v01[ok]
        # orientation: normal from inside (phi > iso) to outside
        flip = ~inside[tuple(e[ok].T)]  # the edge's lower node is outside -> the surface faces -a
        if (a == 1):
            flip = ~flip  # (b, c) = (x, z) is a left-handed pair around y
        q1 = np.stack([v00, v10, v11], 1)
        q2 = np.stack([v00, v11, v01], 1)
        q1[flip] = q1[flip][:, ::-1]
        q2[flip] = q2[flip][:, ::-1]
        tris += [q1, q2]
    tris = np.concatenate(tris) if tris else np.zeros((0, 3), np.int64)
    return verts, tris


def write_obj(path, verts: np.ndarray, tris: np.ndarray) -> None:
    """Wavefront OBJ (1-based indices), written to a temp file and renamed (never half a file)."""
    path = Path(path)
    tmp = path.with_name(path.name + ".part")
    with open(tmp, "w") as f:
        f.write(f"# ferro-art surface: {len(verts)} vertices, {len(tris)} triangles, metres\n")
        np.savetxt(f, verts, fmt="v %.6f %.6f %.6f")
        np.savetxt(f, tris + 1, fmt="f %d %d %d")
    tmp.replace(path)
