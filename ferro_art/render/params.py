"""What the ray marcher reads each frame, as one typed record (written once per frame)."""
import taichi as ti

vec3 = ti.math.vec3

FrameParams = ti.types.struct(
    # camera: position, orthonormal basis, tan(fov / 2), width / height
    cam_pos=vec3, cam_fw=vec3, cam_rt=vec3, cam_up=vec3, tan_half=ti.f32, aspect=ti.f32,
    key=vec3,  # unit vector towards the key soft-box
    exposure=ti.f32,
    step=ti.f32,  # smallest march step (m)
    lipschitz=ti.f32,  # safe march step per unit of -F (m)
    step_spike=ti.f32,  # smallest march step where spikes are (m)
    slope=ti.f32,  # spike slope bound per unit height: 1.2 k max|grad S|
    edge=ti.f32,  # glass edge half-width per unit distance (m/m)
    # spikes (SpikeModel + the spike grid's smoothed pattern state)
    spikes=ti.i32,  # 1: spikes drawn
    k=ti.f32,  # wavenumber of the lattice (rad/m)
    origin=vec3,  # a lattice point (m)
    ndir=vec3,  # mean spike direction
    e1=vec3, e2=vec3,  # planform axes, normal to ndir
    mean_hex=ti.f32, mean_sq=ti.f32,  # <S> of each planform (zero-mean displacement)
    trough_full=ti.f32,  # spike height from which the base sinks by the full <S> (spikes.trough_weight)
    pattern=ti.i32,  # 0 auto, 1 hexagonal, 2 square
    square_above=ti.f32, square_band=ti.f32,
)
