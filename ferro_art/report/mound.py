"""The mound over a magnet against the ferrohydrodynamic Bernoulli balance (issue 11 item 4).

At rest, a linear ferrofluid (M = chi H) under a Kelvin body force mu0 (M . grad) H has
``p* - mu0 Mbar H + rho g z = const`` in the bulk (Rosensweig, Ferrohydrodynamics, sec. 5.2), with
``Mbar H = int_0^H M dH = chi H^2 / 2`` and H the field *inside* the fluid; at a free surface against
air the normal stress balance is ``p* + mu0 M_n^2 / 2 = p0`` (the magnetic normal traction; M_n the
normal component of M just inside). So along the free surface

    h - (chi H^2 / 2 + M_n^2 / 2) mu0 / (rho g) = const,

and the mound between a centre c and a rim r is
``dh = mu0 [(chi H^2/2 + M_n^2/2)_c - (chi H^2/2 + M_n^2/2)_r] / (rho g)``.

Measured here from a simulation, by columns of one spacing square: the surface height of a column is
its highest particle's z (the continuum surface lies half a spacing above; the offset cancels in the
difference), and H is that particle's H from the all-pairs solve (the macroscopic field inside the
fluid). The SPH balance evaluates the body force's potential at the top particles: the one-sided
difference-form gradient of the top layer takes half of it (its consistency sum is 0.51 against
1.02 in the bulk, cubic spline, h = 2 spacings), which puts the effective p = 0 level half a spacing
below the continuum surface, on the top particles' centres. All numpy: no Taichi here.
"""
from __future__ import annotations

import numpy as np

MU0 = 4e-7 * np.pi


def top_particles(x: np.ndarray, spacing: float, size) -> np.ndarray:
    """(nx, ny) index of the highest particle in each spacing x spacing column, -1 where empty."""
    nx, ny = (int(round(float(size[a]) / spacing)) for a in (0, 1))
    ix = np.clip((x[:, 0] / spacing).astype(int), 0, nx - 1)
    iy = np.clip((x[:, 1] / spacing).astype(int), 0, ny - 1)
    col = ix * ny + iy
    order = np.lexsort((x[:, 2], col))  # by column, then z: the last of each column is its top
    last = np.r_[col[order][1:] != col[order][:-1], True]
    top = np.full(nx * ny, -1)
    top[col[order][last]] = order[last]
    return top.reshape(nx, ny)


def column_centres(shape, spacing: float):
    nx, ny = shape
    cx = (np.arange(nx) + 0.5) * spacing
    cy = (np.arange(ny) + 0.5) * spacing
    return np.meshgrid(cx, cy, indexing="ij")


def smooth(a: np.ndarray, radius: int) -> np.ndarray:
    """Box average over (2 radius + 1)^2 columns (edges padded with their own values)."""
    k = 2 * radius + 1
    p = np.pad(a, radius, mode="edge")
    return sum(p[i:i + a.shape[0], j:j + a.shape[1]] for i in range(k) for j in range(k)) / float(k * k)


def surface_normals(height: np.ndarray, spacing: float, radius: int = 2) -> np.ndarray:
    """(nx, ny, 3) unit normals of a column height map, box-smoothed over (2 radius + 1)^2 columns
    (the particles' heights scatter by a few tenths of a spacing: unsmoothed, that noise alone tilts
    the normals by ~15 degrees, and M_n^2 where M lies along the surface grows with the tilt squared)."""
    gx, gy = np.gradient(smooth(height, radius), spacing)
    n = np.stack([-gx, -gy, np.ones_like(height)], -1)
    return n / np.linalg.norm(n, axis=-1, keepdims=True)


def bernoulli_terms(H: np.ndarray, n: np.ndarray, chi: float):
    """Per particle: mu0 chi |H|^2 / 2 (= mu0 Mbar H) and mu0 M_n^2 / 2, M = chi H (Pa)."""
    mbar_h = 0.5 * MU0 * chi * np.einsum("ij,ij->i", H, H)
    mn = chi * np.einsum("ij,ij->i", H, n)
    return mbar_h, 0.5 * MU0 * mn * mn


def measure(snapshots, spacing: float, size, centre_mask, rim_mask, chi: float, rho: float,
            g: float = 9.81, up=(0.0, 0.0, 1.0)) -> dict:
    """The simulated mound and the Bernoulli predictions between the centre and rim columns.

    ``snapshots``: [(x, H), ...] of the settled pool (positions, H at the particles); the surface
    normals come from their mean height map. ``centre_mask(cx, cy)`` and ``rim_mask(cx, cy)`` pick
    columns by their centres. Returns lengths in m, means over the snapshots: ``dh_sim`` (top-particle
    z, centre mean minus rim mean) and its scatter ``dh_sim_std`` between snapshots; ``dh_full``
    (mu0 (Mbar H + M_n^2/2)), ``dh_mbar`` (mu0 Mbar H only), ``dh_up`` (M . up for M_n: what the
    engine's gauge term uses); and per region ``c``/``r`` the mean terms (Pa), H (A/m), tilt (deg).
    """
    tops, heights = [], []
    for x, _ in snapshots:
        top = top_particles(x, spacing, size)
        if (top < 0).any():
            raise ValueError(f"{int((top < 0).sum())} empty columns: the pool ran dry somewhere")
        tops.append(top)
        heights.append(x[top, 2])
    mean_height = np.mean(heights, axis=0)
    normals = surface_normals(mean_height, spacing)
    cx, cy = column_centres(mean_height.shape, spacing)
    masks = {"c": centre_mask(cx, cy), "r": rim_mask(cx, cy)}
    u = np.asarray(up, float)
    rows = []
    for (x, H), top, height in zip(snapshots, tops, heights):
        row = {}
        for name, mask in masks.items():
            hh = H[top[mask]]
            mh, mn2 = bernoulli_terms(hh, normals[mask], chi)
            _, mu2 = bernoulli_terms(hh, np.tile(u, (len(hh), 1)), chi)
            row[name] = dict(z=height[mask].mean(), mbar_h=mh.mean(), mn2=mn2.mean(), mu2=mu2.mean(),
                             H=np.linalg.norm(hh, axis=1).mean())
        rows.append(row)
    out = {}
    for name, mask in masks.items():
        out[name] = {k: float(np.mean([r[name][k] for r in rows])) for k in rows[0][name]}
        out[name]["columns"] = int(mask.sum())
        out[name]["tilt_deg"] = float(np.degrees(np.arccos(np.clip(normals[mask][:, 2], -1, 1))).mean())
    rg = rho * g
    per = lambda f: np.array([f(r["c"]) - f(r["r"]) for r in rows]) / rg  # noqa: E731
    sim = np.array([r["c"]["z"] - r["r"]["z"] for r in rows])
    out["dh_sim"], out["dh_sim_std"] = float(sim.mean()), float(sim.std())
    out["dh_full"] = float(per(lambda t: t["mbar_h"] + t["mn2"]).mean())
    out["dh_mbar"] = float(per(lambda t: t["mbar_h"]).mean())
    out["dh_up"] = float(per(lambda t: t["mbar_h"] + t["mu2"]).mean())
    out["snapshots"] = len(rows)
    return out
