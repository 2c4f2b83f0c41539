"""Studio light and the black dielectric: what the ferrofluid reflects and how the frame is toned.

Ferrofluid is a black dielectric liquid: the carrier (oil or water with ~10 % magnetite) absorbs
whatever enters it, so there is no diffuse light at all; all one sees is the Fresnel reflection
of the room at the surface (n ~ 1.5: 4 % at normal incidence, all of it at grazing). What makes
it beautiful is therefore the room: a dark studio with large soft-boxes (each spike carries a
sharp highlight of them, and the flat pool mirrors them) and a floor.

The room (``environment``) is a function of direction only (infinitely far away): a dark
ceiling and walls, a lit grey floor below the horizon with a brighter band at the horizon (the
cyclorama's curve), a key soft-box towards ``key`` (the preset's ``light_direction``), a fill
strip opposite it and a small overhead soft-box that puts a highlight on every spike tip seen
from any camera. What the camera sees directly past the container (``backdrop``) is the studio's
seamless light-grey sweep and floor; it is left out of the reflections (a photographer's
backdrop lies outside the reflected cone of a pool seen from above).

Tone: the filmic curve (Narkowicz's fit of the ACES reference rendering transform) keeps the
black fluid black (its toe) and rolls the soft-box reflections off softly (its shoulder), then
the sRGB transfer function. Numpy twins of the closed forms (``fresnel``, ``filmic``,
``srgb_encode``) are here for the tests.
"""
import math

import numpy as np
import taichi as ti

REFRACTIVE_INDEX = 1.5  # oil-based carrier with magnetite (a dielectric; absorbs, does not scatter)
GLASS_INDEX = 1.5


def dielectric_f0(n: float) -> float:
    """Reflectance at normal incidence of a dielectric of index n in air: ((n - 1) / (n + 1))^2."""
    return ((n - 1.0) / (n + 1.0)) ** 2


FLUID_F0 = dielectric_f0(REFRACTIVE_INDEX)  # 0.04
GLASS_F0 = dielectric_f0(GLASS_INDEX)

# filmic curve x (a x + b) / (x (c x + d) + e)
FILM_A, FILM_B, FILM_C, FILM_D, FILM_E = 2.51, 0.03, 2.43, 0.59, 0.14

# the room (linear radiance; the key soft-box is the brightest thing in it)
KEY_RADIANCE = 40.0
FILL_RADIANCE = 10.0
TOP_RADIANCE = 24.0
PANEL_RADIANCE = 0.5
PANEL_PITCH = math.pi / 2.0  # four panels round the horizon, centred on the diagonals
PANEL_FILL = 0.2  # of the pitch
PANEL_EL, PANEL_HALF_EL = math.radians(27.5), math.radians(12.5)


def fresnel(cos_theta, f0):
    """Schlick's approximation of the Fresnel reflectance: f0 + (1 - f0)(1 - cos)^5."""
    c = np.clip(np.asarray(cos_theta, float), 0.0, 1.0)
    return f0 + (1.0 - f0) * (1.0 - c) ** 5


def filmic(x):
    """Display-linear value of scene-linear x (>= 0): toe near 0, shoulder to 1."""
    x = np.maximum(np.asarray(x, float), 0.0)
    return np.clip(x * (FILM_A * x + FILM_B) / (x * (FILM_C * x + FILM_D) + FILM_E), 0.0, 1.0)


def srgb_encode(v):
    """sRGB transfer function of display-linear v in [0, 1]."""
    v = np.clip(np.asarray(v, float), 0.0, 1.0)
    return np.where(v <= 0.0031308, 12.92 * v, 1.055 * v ** (1.0 / 2.4) - 0.055)


TONE_LUT = 4096  # entries of the tone table (max error 0.0014 of an 8-bit level, tests/test_look.py)


def tone_table(n: int = TONE_LUT) -> np.ndarray:
    """srgb_encode(filmic(x)) at x = s / (1 - s), s = 0, 1/n, ..., 1 (n + 1 entries, float32):
    the display value of a scene-linear x by linear interpolation in s = x / (1 + x) (the
    march tones every pixel; two pows and a division each are most of that pass)."""
    s = np.arange(n + 1, dtype=float) / n
    x = np.where(s < 1.0, s / np.maximum(1.0 - s, 1e-30), 1e30)
    return srgb_encode(filmic(np.minimum(x, 1e6))).astype(np.float32)


def tone_lookup(table, x):
    """numpy twin of the march's table lookup (RayMarcher.tone)."""
    n = len(table) - 1
    x = np.maximum(np.asarray(x, float), 0.0)
    f = x / (1.0 + x) * n
    i = np.minimum(np.floor(f).astype(int), n - 1)
    w = f - i
    return table[i] * (1.0 - w) + table[i + 1] * w


def luminance(rgb8):
    """Rec. 709 luma of 8-bit sRGB pixels (..., 3), in 0..255 (what the look is measured in)."""
    c = np.asarray(rgb8, float)
    return 0.2126 * c[..., 0] + 0.7152 * c[..., 1] + 0.0722 * c[..., 2]


# ---------------------------------------------------------------------------- Taichi
@ti.func
def fresnel_ti(cos_theta, f0):
    c = ti.min(ti.max(cos_theta, 0.0), 1.0)
    q = 1.0 - c
    q2 = q * q
    return f0 + (1.0 - f0) * q2 * q2 * q  # (1 - c)^5 without pow (per shaded sample)


@ti.func
def filmic_ti(x):
    x = ti.max(x, 0.0)
    return ti.min(ti.max(x * (FILM_A * x + FILM_B) / (x * (FILM_C * x + FILM_D) + FILM_E), 0.0), 1.0)


@ti.func
def srgb_ti(v):
    v = ti.min(ti.max(v, 0.0), 1.0)
    r = 12.92 * v
    if v > 0.0031308:
        r = 1.055 * ti.pow(v, 1.0 / 2.4) - 0.055
    return r


@ti.func
def _smooth_edge(a, half):
    # 1 inside |a| < 0.8 half, 0 beyond half, a smooth ramp between: soft-box edges are soft
    # over a fifth of their size (a diffuser's falloff), not aliased
    t = ti.min(ti.max((ti.abs(a) - 0.8 * half) / (0.2 * half), 0.0), 1.0)
    return 1.0 - t * t * (3.0 - 2.0 * t)


@ti.func
def softbox(d, c, half_w, half_h):
    """1 where direction d sees the rectangle of half-size (half_w, half_h) (tangents) centred
    on unit direction c (its long side horizontal), 0 outside."""
    e1 = c.cross(ti.Vector([0.0, 0.0, 1.0])).normalized(1e-12)
    e2 = e1.cross(c)
    r = 0.0
    cz = d.dot(c)
    if cz > 0.0:
        r = _smooth_edge(d.dot(e1) / cz, half_w) * _smooth_edge(d.dot(e2) / cz, half_h)
    return r


@ti.func
def room(d):
    """The studio around the fluid without its lights: dark above the horizon, a lit floor below,
    a brighter cyclorama band at the horizon."""
    z = d[2]
    c = ti.Vector([0.0, 0.0, 0.0])
    if z >= 0.0:
        # dark walls (the cyclorama is lit below and fades into the dark ceiling)
        c = ti.Vector([0.035, 0.036, 0.038]) + ti.Vector([0.16, 0.16, 0.17]) * ti.exp(-z / 0.1)
        # four tall diffuser panels on the diagonals, 15-40 deg up: what a flat pool seen from
        # above mirrors, whatever the camera's azimuth (the dark gaps between them give the
        # reflection its structure)
        el = ti.asin(ti.min(z, 1.0))
        az = ti.atan2(d[1], d[0])
        q = az / PANEL_PITCH - ti.floor(az / PANEL_PITCH) - 0.5  # -1/2..1/2 across a panel pitch
        c += ti.Vector([0.97, 0.98, 1.0]) * (PANEL_RADIANCE * _smooth_edge(q, PANEL_FILL / 2.0)
                                             * _smooth_edge(el - PANEL_EL, PANEL_HALF_EL))
    else:
        c = ti.Vector([0.16, 0.155, 0.15]) + ti.Vector([0.10, 0.10, 0.10]) * ti.exp(z / 0.08)
    return c


@ti.func
def environment(d, key):
    """Radiance seen along unit direction d: the room and its soft-boxes (key towards ``key``)."""
    fill = ti.Vector([-key[0], -key[1], 0.45]).normalized(1e-12)
    c = room(d)
    c += ti.Vector([1.0, 0.98, 0.95]) * (KEY_RADIANCE * softbox(d, key, 0.42, 0.28))
    c += ti.Vector([0.88, 0.92, 1.0]) * (FILL_RADIANCE * softbox(d, fill, 0.75, 0.12))
    # overhead: seen by upward-facing flanks near every spike tip; the c x z axis is undefined
    # straight up, so it is a disc (|d_xy| / d_z < tan 14 deg)
    if d[2] > 0.0:
        rr = ti.sqrt(d[0] * d[0] + d[1] * d[1]) / d[2]
        c += ti.Vector([1.0, 1.0, 1.0]) * (TOP_RADIANCE * _smooth_edge(rr, 0.25))
    return c


@ti.func
def backdrop(d):
    """What a ray that misses everything sees: the seamless light-grey sweep behind the set."""
    z = ti.max(d[2], 0.0)
    return ti.Vector([0.62, 0.63, 0.65]) - 0.35 * z


@ti.func
def stage_floor(p, size):
    """The light floor the container stands on, with a soft contact shadow around its foot."""
    lx, ly = size[0], size[1]
    dx = ti.max(ti.max(-p[0], p[0] - lx), 0.0)
    dy = ti.max(ti.max(-p[1], p[1] - ly), 0.0)
    dist = ti.sqrt(dx * dx + dy * dy)
    occl = 1.0 - 0.5 * ti.exp(-dist / (0.06 * ti.max(lx, ly)))
    r = ti.sqrt(p[0] * p[0] + p[1] * p[1]) / (6.0 * ti.max(lx, ly))
    return ti.Vector([0.56, 0.55, 0.54]) * occl * (1.0 - 0.3 * ti.min(r, 1.0))


@ti.func
def black_dielectric(d, n, key, valley):
    """Radiance leaving the fluid's surface towards the camera (view direction d, unit normal n):
    the Fresnel-weighted reflection of the studio, no diffuse term. ``valley`` in [0, 1] darkens
    what a spike valley reflects (it sees the neighbouring black spikes, not the room)."""
    cosv = ti.max(-d.dot(n), 0.0)
    refl = d - 2.0 * d.dot(n) * n
    return fresnel_ti(cosv, FLUID_F0) * environment(refl, key) * (1.0 - valley)
