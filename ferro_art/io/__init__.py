"""The I/O edges: ``osc`` (live control in), ``audio`` (audio-reactive input), ``sinks`` (frames out).

Inputs only write :class:`ferro_art.controls.Controls`; sinks only take RGB frames. Nothing here
imports Taichi or the engine.
"""


def ffmpeg_exe() -> str:
    """The ffmpeg binary shipped with imageio-ffmpeg (no system ffmpeg needed)."""
    import imageio_ffmpeg

    return imageio_ffmpeg.get_ffmpeg_exe()
