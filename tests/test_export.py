"""Surface-mesh export: surface nets on a closed form (a sphere) and mesh consistency."""
import numpy as np

from ferro_art.io.export import surface_nets, write_obj


def sphere_grid(r=0.01, n=41, L=0.03):
    dx = L / (n - 1)
    g = np.arange(n) * dx
    X, Y, Z = np.meshgrid(g, g, g, indexing="ij")
    d = np.sqrt((X - L / 2) ** 2 + (Y - L / 2) ** 2 + (Z - L / 2) ** 2)
    return np.clip(0.5 + (r - d) / (2 * dx), 0, 1), np.array([dx] * 3), r, L  # phi = 1/2 on the sphere


def test_vertices_lie_on_the_sphere_and_mesh_is_closed_and_outward(tmp_path):
    phi, dx, r, L = sphere_grid()
    v, t = surface_nets(phi, dx)
    d = np.linalg.norm(v - L / 2, axis=1)
    assert np.abs(d - r).max() < 0.25 * dx[0]  # vertices within a quarter cell of the sphere
    # closed 2-manifold: every undirected edge is used by exactly two triangles
    e = np.sort(np.concatenate([t[:, [0, 1]], t[:, [1, 2]], t[:, [2, 0]]]), axis=1)
    _, counts = np.unique(e, axis=0, return_counts=True)
    assert (counts == 2).all()
    # outward: the signed volume (divergence theorem) equals the sphere's volume within 3 %
    a, b, c = v[t[:, 0]], v[t[:, 1]], v[t[:, 2]]
    vol = np.einsum("ij,ij->i", a - L / 2, np.cross(b - L / 2, c - L / 2)).sum() / 6
    assert abs(vol / (4 / 3 * np.pi * r**3) - 1) < 0.03, vol
    write_obj(tmp_path / "s.obj", v, t)
    lines = (tmp_path / "s.obj").read_text().splitlines()
    assert sum(l.startswith("v ") for l in lines) == len(v) and sum(l.startswith("f ") for l in lines) == len(t)
