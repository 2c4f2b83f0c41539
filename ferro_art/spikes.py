"""Rosensweig spikes: onset, spacing law, the planform height fields and the spike state.

Pure numpy closed forms (no Taichi here); the renderer's Taichi kernels
(``ferro_art/render/spike_grid.py``, ``ferro_art/render/raymarch.py``) evaluate the same
formulas and are tested against these twins.

Physics (docs/physics.md §7-9, Cowley & Rosensweig 1967):

* critical wavenumber of a deep layer ``k_c = sqrt(d_rho g / sigma)``, ``lambda_c = 2 pi / k_c``;
* critical magnetization (paper eq. 16 with gamma = r0 = 1 + chi, a linear fluid)
  ``Mc^2 = (2 / mu0) (1 + 1 / r0) sqrt(d_rho g sigma)``;
* applied (far) field at onset ``Hc = Mc (1 + chi) / chi`` (flat layer, normal field:
  ``H_in = H0 / (1 + chi)``, ``M = chi H_in``), i.e.
  ``Hc^2 = 2 (1 + chi)(2 + chi) sqrt(d_rho g sigma) / (chi^2 mu0)``.

Amplitude convention (eq. 15, ``C0 = beta H``). The preset's ``spikes.beta`` is read as
"spike height per onset field, in onset wavelengths": the peak-to-trough height of the
pattern is ``beta * lambda_c * M / Mc`` (``M / Mc = H / Hc`` for a linear fluid), so the
eq.-15 coefficient is ``C0 / H = beta * lambda_c / (R * Hc)`` with ``R`` the raw range
(max - min) of the planform (4.5 for eq. 14, 4 for the square pattern); see
:func:`eq15_coefficient`.

Volume: the displacement applied to the surface is ``height * (S - <S>)`` where ``S`` is the
shaped planform in [0, 1] and ``<S>`` its mean over one lattice period, so the mean
displacement over the spiked region is zero (the paper's mapping does not conserve volume,
docs/physics.md §9.3).
"""
from __future__ import annotations

import dataclasses
import functools
import math

import numpy as np

MU0 = 4e-7 * math.pi
SQRT3 = math.sqrt(3.0)

# Raw ranges of the planforms: eq. 14 lies in [-3/2, 3] (minimum at the honeycomb sites
# where the three phases are 2 pi / 3 apart), the square field in [-2, 2].
HEX_MIN, HEX_MAX = -1.5, 3.0
SQUARE_MIN, SQUARE_MAX = -2.0, 2.0


# --------------------------------------------------------------------------- onset
def critical_wavenumber(d_rho: float, g: float, sigma: float) -> float:
    """k_c = sqrt(d_rho g / sigma) in 1/m (capillary wavenumber; docs/physics.md §7.1)."""
    return math.sqrt(d_rho * g / sigma)


def critical_wavelength(d_rho: float, g: float, sigma: float) -> float:
    """lambda_c = 2 pi / k_c in m (9.2 mm for a water-based fluid)."""
    return 2.0 * math.pi / critical_wavenumber(d_rho, g, sigma)


def critical_magnetization(rho_fluid: float, rho_outer: float, g: float, sigma: float, chi: float) -> float:
    """Mc in A/m from eq. 16 with gamma = r0 = 1 + chi (docs/physics.md §7.1).

    Mc^2 = (2 / mu0) (1 + 1 / r0) sqrt((rho_fluid - rho_outer) g sigma).
    """
    d_rho = rho_fluid - rho_outer
    if d_rho <= 0.0 or sigma <= 0.0 or g <= 0.0:
        raise ValueError("need rho_fluid > rho_outer, sigma > 0 and g > 0")
    r0 = 1.0 + chi
    return math.sqrt((2.0 / MU0) * (1.0 + 1.0 / r0) * math.sqrt(d_rho * g * sigma))


def critical_field(rho_fluid: float, rho_outer: float, g: float, sigma: float, chi: float) -> float:
    """Applied field at onset Hc in A/m (flat layer, normal field: Hc = Mc (1 + chi) / chi).

    Equal to sqrt(2 (1+chi)(2+chi) sqrt(d_rho g sigma) / (chi^2 mu0)) (docs/physics.md §7.1).
    """
    if chi <= 0.0:
        return math.inf
    return critical_magnetization(rho_fluid, rho_outer, g, sigma, chi) * (1.0 + chi) / chi


def spike_wavelength(M, Mc: float, lambda_c: float, exponent: float):
    """Planform wavelength lambda = 2 pi / k at magnetization M.

    Documented law lambda = lambda_c (Mc / M)^p for M >= Mc, lambda_c below (the measured
    spacing shrinks modestly as the field grows, paper Fig. 8; p = spikes.wavelength_exponent).
    The nearest-spike distance of the hexagonal pattern is 2 lambda / sqrt(3).
    """
    ratio = np.maximum(np.asarray(M, dtype=float) / Mc, 1.0)
    out = lambda_c * ratio ** (-exponent)
    return float(out) if np.ndim(out) == 0 else out


# --------------------------------------------------------------------------- planforms
def hexagonal_height(x, y, k, c0):
    """Eq. 14: c0 [cos(k/2 (sqrt3 x + y)) + cos(k/2 (sqrt3 x - y)) + cos(k y)].

    Maxima (3 c0) on a triangular lattice with nearest-peak distance 4 pi / (sqrt3 k).
    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    return c0 * (np.cos(0.5 * k * (SQRT3 * x + y)) + np.cos(0.5 * k * (SQRT3 * x - y)) + np.cos(k * y))


def square_height(x, y, k, c0):
    """Eq. 13 with Omega = {(k, 0), (0, k)} (C1 = C2 chosen for cosines): c0 [cos(k x) + cos(k y)].

    Maxima (2 c0) on a square lattice of side 2 pi / k.
    """
    x = np.asarray(x, dtype=float)
    y = np.asarray(y, dtype=float)
    return c0 * (np.cos(k * x) + np.cos(k * y))


def spike_profile(s, sharpness: float = 1.5):
    """Shape a normalised planform s in [0, 1] (1 at the peaks) into a spike profile in [0, 1].

    S = (1 - sqrt(1 - s))^q. Near a peak s = 1 - c r^2, so 1 - sqrt(1 - s) = sqrt(c) r: the round
    cosine cap becomes a cone with a sharp tip (real spikes are cone-like); q > 1 makes the
    flanks concave and the troughs broad and flat. q = sharpness.
    """
    s = np.clip(np.asarray(s, dtype=float), 0.0, 1.0)
    return (1.0 - np.sqrt(1.0 - s)) ** sharpness


def normalised_hexagonal(x, y, k):
    """Eq. 14 with c0 = 1 mapped linearly to [0, 1]."""
    return (hexagonal_height(x, y, k, 1.0) - HEX_MIN) / (HEX_MAX - HEX_MIN)


def normalised_square(x, y, k):
    """The square field with c0 = 1 mapped linearly to [0, 1]."""
    return (square_height(x, y, k, 1.0) - SQUARE_MIN) / (SQUARE_MAX - SQUARE_MIN)


@functools.lru_cache(maxsize=32)
def profile_mean(pattern: str, sharpness: float = 1.5, samples: int = 512) -> float:
    """<S> over one lattice period (k = 1), subtracted from S so the spikes keep the volume.

    hexagonal: the rectangle [0, 4 pi / sqrt3) x [0, 4 pi) is a period (two lattice sites);
    square: [0, 2 pi)^2. Midpoint sampling of a smooth periodic function is spectrally accurate.
    """
    if pattern == "hexagonal":
        lx, ly, fn = 4.0 * math.pi / SQRT3, 4.0 * math.pi, normalised_hexagonal
    elif pattern == "square":
        lx, ly, fn = 2.0 * math.pi, 2.0 * math.pi, normalised_square
    else:
        raise ValueError(pattern)
    u = (np.arange(samples) + 0.5) / samples
    x, y = np.meshgrid(u * lx, u * ly, indexing="ij")
    return float(spike_profile(fn(x, y, 1.0), sharpness).mean())


@functools.lru_cache(maxsize=32)
def profile_max_slope(sharpness: float = 1.5, samples: int = 1024) -> float:
    """max |grad S| / k over both planforms (bounds the spikes' slope: height * k * this)."""
    out = 0.0
    for fn, lx, ly in ((normalised_hexagonal, 4.0 * math.pi / SQRT3, 4.0 * math.pi),
                       (normalised_square, 2.0 * math.pi, 2.0 * math.pi)):
        x, y = np.meshgrid(np.linspace(0, lx, samples), np.linspace(0, ly, samples), indexing="ij")
        S = spike_profile(fn(x, y, 1.0), sharpness)
        gx, gy = np.gradient(S, x[:, 0], y[0])
        out = max(out, float(np.hypot(gx, gy).max()))
    return 1.02 * out  # 2 % for the finite-difference underestimate at the cone tip


def square_weight(M_over_Mc, square_above: float, pattern: str = "auto", band: float = 0.15):
    """Weight of the square pattern (0: hexagons, 1: squares).

    auto: hexagons at onset, squares at high field (docs/physics.md §8.5); the switch is blended
    over +-band (relative) around ``square_above`` so no seam appears where the field crosses it.
    """
    if pattern == "hexagonal":
        return np.zeros_like(np.asarray(M_over_Mc, dtype=float))
    if pattern == "square":
        return np.ones_like(np.asarray(M_over_Mc, dtype=float))
    r = np.asarray(M_over_Mc, dtype=float)
    t = np.clip((r - square_above * (1.0 - band)) / (2.0 * band * square_above), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def planform_axes(direction):
    """Unit axes (e1, e2) of the pattern plane normal to the spike direction d.

    e1 is x projected onto the plane (y if d is nearly along x), e2 = d x e1, so for d = z
    the pattern coordinates are (x, y).
    """
    d = np.asarray(direction, float)
    d = d / np.linalg.norm(d)
    e1 = np.array([1.0, 0.0, 0.0]) - d[0] * d
    if np.linalg.norm(e1) < 0.3:
        e1 = np.array([0.0, 1.0, 0.0]) - d[1] * d
    e1 /= np.linalg.norm(e1)
    return e1, np.cross(d, e1)


LEAN = 0.6  # fraction of the local field's deviation from the mean spike direction followed


def lean_direction(d, n, lean: float = LEAN):
    """Spike direction: the mean direction n plus lean times the local deviation d - n."""
    d = np.atleast_2d(np.asarray(d, float))
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    n = np.asarray(n, float) / np.linalg.norm(n)
    e = n + lean * (d - n)
    return e / np.linalg.norm(e, axis=1, keepdims=True)


def pattern_coordinates(p, origin, n):
    """Planform coordinates (u, v) of points p (numpy twin of the march kernel): p on the plane
    through origin normal to the mean spike direction n. Invariant along n, so the lattice is
    regular in metres however high the surface; the surface is displaced along the local
    (leaning) direction, so a spike is a cone sheared along it with its tip on the lattice.
    """
    p = np.atleast_2d(np.asarray(p, float))
    n = np.asarray(n, float) / np.linalg.norm(n)
    rel = p - np.asarray(origin, float)
    e1, e2 = planform_axes(n)
    return rel @ e1, rel @ e2


TROUGH_FULL = 0.3  # spike height (in onset wavelengths) from which the base sinks by the full <S>


def trough_weight(height, lambda_c: float):
    """How much of its <S> the base between spikes of this height sinks: a smoothstep from 0 at
    height 0 to 1 at TROUGH_FULL lambda_c.

    The zero-mean displacement (the fluid in the spikes comes from the base) is what a settled
    spiked layer does, but where the height ramps down at the rim of the spiked region it sank
    the base around the low spikes there too: a shallow trench with small bumps in it (on the
    default still, below a tenth of the tallest height: base 0.09 mm down, bumps 0.37 mm up; now
    0.02 and 0.43 mm). Low spikes now stand on the level surface; tall ones keep the zero mean
    (the volume change of a spiked pool stays < 1 %, tests/test_render.py)."""
    t = np.clip(np.asarray(height, dtype=float) / (TROUGH_FULL * lambda_c), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def spike_displacement(u, v, k, height, w_square=0.0, sharpness: float = 1.5, lambda_c=None):
    """Signed displacement along the field direction at planform coordinates (u, v).

    height is the peak-to-trough spike height (m); the result is height (S - g <S>) with g the
    :func:`trough_weight` of the height (lambda_c None: g = 1, zero mean), so a height of at
    least TROUGH_FULL lambda_c integrates to zero over whole periods.
    """
    s_hex = spike_profile(normalised_hexagonal(u, v, k), sharpness)
    s_sq = spike_profile(normalised_square(u, v, k), sharpness)
    m_hex = profile_mean("hexagonal", sharpness)
    m_sq = profile_mean("square", sharpness)
    w = np.asarray(w_square, dtype=float)
    g = 1.0 if lambda_c is None else trough_weight(height, lambda_c)
    return height * ((1.0 - w) * (s_hex - g * m_hex) + w * (s_sq - g * m_sq))


# --------------------------------------------------------------------------- amplitude
MAX_HEIGHT_WAVELENGTHS = 1.0  # spikes are at most ~one onset wavelength tall (aspect limit)


def spike_height(M, Mc: float, lambda_c: float, beta: float, cap: float = MAX_HEIGHT_WAVELENGTHS):
    """Peak-to-trough spike height (m) at magnetization M: beta lambda_c M / Mc (eq. 15),
    capped at cap * lambda_c (near a strong magnet eq. 15 would grow without bound)."""
    return np.minimum(beta * lambda_c * np.asarray(M, dtype=float) / Mc, cap * lambda_c)


def eq15_coefficient(beta: float, lambda_c: float, Hc: float, pattern: str = "hexagonal") -> float:
    """The paper's beta in C0 = beta H (m per A/m) equivalent to the preset's beta."""
    rng = (HEX_MAX - HEX_MIN) if pattern == "hexagonal" else (SQUARE_MAX - SQUARE_MIN)
    return beta * lambda_c / (rng * Hc)


# --------------------------------------------------------------------------- spike state
def hysteresis_on(on, M, Mc: float, hysteresis: float):
    """Switch rule: on above Mc, off below (1 - hysteresis) Mc, unchanged in between.

    The Rosensweig onset is a hysteretic jump to finite-amplitude hexagons (docs/physics.md §8.6).
    """
    on = np.asarray(on, dtype=bool)
    M = np.asarray(M, dtype=float)
    return np.where(M > Mc, True, np.where(M < (1.0 - hysteresis) * Mc, False, on))


def update_amplitude(a, target, dt: float, tau: float):
    """First-order relaxation of the amplitude towards target over dt (exact for constant target).

    a(t + dt) = target + (a - target) exp(-dt / tau); tau = 0 jumps at once.
    """
    a = np.asarray(a, dtype=float)
    if tau <= 0.0:
        return np.asarray(target, dtype=float) + 0.0 * a
    f = math.exp(-dt / tau)
    return target + (a - target) * f


class SpikeState:
    """Spike amplitude at a set of points (numpy reference of the renderer's grid state).

    step(M, dt) applies :func:`hysteresis_on` then relaxes the height towards
    :func:`spike_height` (on) or 0 (off) with time constant tau.
    """

    def __init__(self, shape, Mc: float, lambda_c: float, beta: float, tau: float, hysteresis: float):
        self.Mc, self.lambda_c, self.beta, self.tau, self.hysteresis = Mc, lambda_c, beta, tau, hysteresis
        self.on = np.zeros(shape, dtype=bool)
        self.height = np.zeros(shape, dtype=float)

    def step(self, M, dt: float):
        self.on = hysteresis_on(self.on, M, self.Mc, self.hysteresis)
        target = np.where(self.on, spike_height(M, self.Mc, self.lambda_c, self.beta), 0.0)
        self.height = update_amplitude(self.height, target, dt, self.tau)
        return self.height


# --------------------------------------------------------------------------- the spike model
SHARPNESS = 1.5  # spike_profile exponent q: sharp tips, rounded bases (the renderer's t sqrt t)
SQUARE_BAND = 0.15  # relative width of the hexagon -> square blend (square_weight)


@dataclasses.dataclass(frozen=True)
class SpikeModel:
    """Everything the renderer needs to draw spikes, computed from the scene here (the renderer
    computes no onset physics): onset magnetization and wavelength, the height law (eq. 15 as
    ``beta lambda_c M / Mc`` capped), the spacing law, the planform and the state's dynamics."""

    Mc: float  # critical magnetization (A/m), eq. 16
    lambda_c: float  # onset wavelength (m)
    chi: float  # susceptibility: M = chi H in the fluid
    m_per_h: float  # M per unit of the H handed to the renderer (chi, or chi/(1+chi) for an applied field)
    beta: float  # height at onset in onset wavelengths
    cap: float  # largest height in onset wavelengths
    wavelength_exponent: float
    time_constant: float  # s
    hysteresis: float
    pattern: str  # auto | hexagonal | square
    square_above: float
    square_band: float = SQUARE_BAND
    sharpness: float = SHARPNESS
    lean: float = LEAN

    @property
    def h_ref(self) -> float:
        """|H| (as handed to the renderer) that gives M = Mc."""
        return self.Mc / max(self.m_per_h, 1e-12)

    def height(self, M):
        return spike_height(M, self.Mc, self.lambda_c, self.beta, self.cap)

    def wavelength(self, M):
        return spike_wavelength(M, self.Mc, self.lambda_c, self.wavelength_exponent)


def spike_model(material, spikes_cfg, gravity: float = 9.81, applied_field: bool = False):
    """The scene's :class:`SpikeModel` from its ``[material]`` and ``[spikes]`` sections (objects or
    dicts), or None when spikes are off. ``applied_field``: the H the renderer gets is the applied
    field, not the field in the fluid (flat layer: H_in = H0 / (1 + chi))."""
    get = (lambda c, k: c[k]) if isinstance(spikes_cfg, dict) else getattr
    if spikes_cfg is None or not bool(get(spikes_cfg, "enabled")):
        return None
    mget = (lambda c, k: c[k]) if isinstance(material, dict) else getattr
    rho, rho_out = float(mget(material, "rest_density")), float(mget(material, "outer_density"))
    sigma, chi = float(mget(material, "surface_tension")), float(mget(material, "susceptibility"))
    return SpikeModel(
        Mc=critical_magnetization(rho, rho_out, gravity, sigma, chi),
        lambda_c=critical_wavelength(rho - rho_out, gravity, sigma),
        chi=chi, m_per_h=chi / (1.0 + chi) if applied_field else chi,
        beta=float(get(spikes_cfg, "beta")), cap=MAX_HEIGHT_WAVELENGTHS,
        wavelength_exponent=float(get(spikes_cfg, "wavelength_exponent")),
        time_constant=float(get(spikes_cfg, "time_constant")),
        hysteresis=float(get(spikes_cfg, "hysteresis")),
        pattern=str(get(spikes_cfg, "pattern")), square_above=float(get(spikes_cfg, "square_above")),
    )
