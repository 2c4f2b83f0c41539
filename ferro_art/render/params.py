"""What the ray marcher reads each frame, as one typed record (written once per frame).

The record is handed over as a flat float32 array (:func:`pack`, one ndarray argument) and
unpacked into the ``FrameParams`` field by one kernel: a struct argument built from Python
vectors cost ~1.5 ms of Python a frame (issue 21). float32 rounds a Python float exactly as the
struct argument did, and the two integer members are small, so the record is the same.
"""
import numpy as np
import taichi as ti

vec3 = ti.math.vec3

# (name, components, integer): the record's members in order
LAYOUT = (
    # camera: position, orthonormal basis, tan(fov / 2), width / height
    ("cam_pos", 3, False), ("cam_fw", 3, False), ("cam_rt", 3, False), ("cam_up", 3, False),
    ("tan_half", 1, False), ("aspect", 1, False),
    ("key", 3, False),  # unit vector towards the key soft-box
    ("exposure", 1, False),
    ("step", 1, False),  # smallest march step (m)
    ("lipschitz", 1, False),  # safe march step per unit of -F (m)
    ("step_spike", 1, False),  # smallest march step where spikes are (m)
    ("slope", 1, False),  # spike slope bound per unit height: 1.2 k max|grad S|
    ("edge", 1, False),  # glass edge half-width per unit distance (m/m)
    # spikes (SpikeModel + the spike grid's smoothed pattern state)
    ("spikes", 1, True),  # 1: spikes drawn
    ("k", 1, False),  # wavenumber of the lattice (rad/m)
    ("origin", 3, False),  # a lattice point (m)
    ("ndir", 3, False),  # mean spike direction
    ("e1", 3, False), ("e2", 3, False),  # planform axes, normal to ndir
    ("mean_hex", 1, False), ("mean_sq", 1, False),  # <S> of each planform (zero-mean displacement)
    ("trough_full", 1, False),  # spike height from which the base sinks by the full <S> (spikes.trough_weight)
    ("pattern", 1, True),  # 0 auto, 1 hexagonal, 2 square
    ("square_above", 1, False), ("square_band", 1, False),
)

FrameParams = ti.types.struct(**{name: (vec3 if n == 3 else (ti.i32 if integer else ti.f32))
                                 for name, n, integer in LAYOUT})

OFFSETS = {}
_o = 0
for _name, _n, _ in LAYOUT:
    OFFSETS[_name] = _o
    _o += _n
SIZE = _o


def pack(values: dict) -> np.ndarray:
    """The record as a flat float32 array (every member of LAYOUT; vectors as 3 numbers)."""
    buf = np.empty(SIZE, np.float32)
    for name, n, _ in LAYOUT:
        o = OFFSETS[name]
        v = values[name]
        if n == 1:
            buf[o] = v
        else:
            buf[o:o + 3] = v
    return buf


@ti.func
def unpack(prm: ti.template(), buf: ti.template()):
    """Write the flat record ``buf`` (what :func:`pack` made) into the FrameParams field ``prm``."""
    for name, n, integer in ti.static(LAYOUT):
        o = ti.static(OFFSETS[name])
        member = ti.static(getattr(prm, name))
        if ti.static(n == 3):
            member[None] = ti.Vector([buf[o], buf[o + 1], buf[o + 2]])
        elif ti.static(integer):
            member[None] = ti.cast(buf[o], ti.i32)
        else:
            member[None] = buf[o]
