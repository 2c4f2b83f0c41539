"""Taichi start-up: ``ti.init`` exactly once per process, on the arch the caller chose.

Nothing in ferro_art calls ``ti.init`` at import time; the CLI, the tests and the public
``Simulation`` call :func:`init` and every later call is a no-op that returns the arch already in
use (Taichi would otherwise reset every field).

The arches: ``cuda`` (NVIDIA), ``metal`` (Apple), ``vulkan`` (AMD, Intel, NVIDIA, and the
software rasterizer llvmpipe/lavapipe, which is correct but slow), ``cpu``. A request for one of
them is kept or refused with :class:`BackendError`, never silently swapped: Taichi itself falls back
to the CPU when a GPU backend can not start, and :func:`init` checks for that. ``auto`` prefers
CUDA, then Metal on macOS, then a *hardware* Vulkan device, then the CPU; a software Vulkan device is
never chosen by ``auto`` (on a laptop without a GPU driver it would be ~10x slower than the CPU
backend).
"""
from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import os
import platform
import sys
from dataclasses import dataclass

import taichi as ti

ARCHES = ("auto", "cuda", "metal", "vulkan", "cpu")
GPU_ARCHES = ("cuda", "metal", "vulkan")

_ARCH: str | None = None
_DEVICE: str = ""


class BackendError(RuntimeError):
    """The arch asked for can not be had: no driver or device, or Taichi already runs on another arch."""


# ---- what the machine has, without starting Taichi ------------------------------------------------

@dataclass(frozen=True)
class VulkanDevice:
    name: str
    kind: str  # "discrete", "integrated", "virtual", "cpu" (software), "other"
    api: str   # "1.3.230"

    @property
    def software(self) -> bool:
        return self.kind == "cpu"


_VK_KINDS = {0: "other", 1: "integrated", 2: "discrete", 3: "virtual", 4: "cpu"}


class _VkInstanceCreateInfo(ctypes.Structure):
    _fields_ = [("sType", ctypes.c_uint32), ("pNext", ctypes.c_void_p), ("flags", ctypes.c_uint32),
                ("pApplicationInfo", ctypes.c_void_p), ("enabledLayerCount", ctypes.c_uint32),
                ("ppEnabledLayerNames", ctypes.c_void_p), ("enabledExtensionCount", ctypes.c_uint32),
                ("ppEnabledExtensionNames", ctypes.c_void_p)]


def vulkan_devices() -> list[VulkanDevice]:
    """The Vulkan physical devices the loader sees (empty without a loader or a driver).

    Asked through the loader itself (ctypes, four core 1.0 calls), so that ``auto`` can tell a GPU
    from llvmpipe before Taichi starts, and the stats can name the device.
    """
    name = ctypes.util.find_library("vulkan") or ("libvulkan.so.1" if sys.platform.startswith("linux") else None)
    if name is None:
        return []
    try:
        vk = ctypes.CDLL(name)
    except OSError:
        return []
    info = _VkInstanceCreateInfo(sType=1)  # VK_STRUCTURE_TYPE_INSTANCE_CREATE_INFO
    inst = ctypes.c_void_p()
    try:
        if vk.vkCreateInstance(ctypes.byref(info), None, ctypes.byref(inst)) != 0:
            return []
    except (AttributeError, OSError):
        return []
    out = []
    try:
        count = ctypes.c_uint32(0)
        vk.vkEnumeratePhysicalDevices(inst, ctypes.byref(count), None)
        handles = (ctypes.c_void_p * max(1, count.value))()
        vk.vkEnumeratePhysicalDevices(inst, ctypes.byref(count), handles)
        for k in range(count.value):
            props = ctypes.create_string_buffer(4096)  # VkPhysicalDeviceProperties is 824 bytes
            vk.vkGetPhysicalDeviceProperties(ctypes.c_void_p(handles[k]), props)
            api = int.from_bytes(props.raw[0:4], "little")
            kind = _VK_KINDS.get(int.from_bytes(props.raw[16:20], "little"), "other")
            dev_name = props.raw[20:276].split(b"\0", 1)[0].decode("utf-8", "replace")
            out.append(VulkanDevice(dev_name, kind, f"{(api >> 22) & 0x7F}.{(api >> 12) & 0x3FF}.{api & 0xFFF}"))
    finally:
        vk.vkDestroyInstance(inst, None)
    return out


def taichi_vulkan_device(devices: list[VulkanDevice]) -> VulkanDevice | None:
    """The device Taichi's Vulkan backend will pick: ``TI_VISIBLE_DEVICE`` if set, else the best score
    (Taichi 1.7: discrete +1000, integrated +500, then the API's minor version)."""
    if not devices:
        return None
    vis = os.environ.get("TI_VISIBLE_DEVICE", "")
    if vis.isdigit() and int(vis) < len(devices):
        return devices[int(vis)]
    score = {"discrete": 1000, "integrated": 500}
    return max(devices, key=lambda d: score.get(d.kind, 0) + 100 * int(d.api.split(".")[1]))


def has_cuda_driver() -> bool:
    return ctypes.util.find_library("cuda") is not None


def auto_choice() -> str:
    """What ``auto`` starts: CUDA where a driver is, Metal on macOS, a hardware Vulkan device, else the CPU."""
    if has_cuda_driver():
        return "cuda"
    if sys.platform == "darwin" and platform.machine() == "arm64":
        return "metal"
    dev = taichi_vulkan_device(vulkan_devices())
    if dev is not None and not dev.software:
        return "vulkan"
    return "cpu"


# ---- start ------------------------------------------------------------------------------------------

def init(arch: str = "auto", *, debug: bool = False) -> str:
    """Initialise Taichi once and return the arch in use ("cuda", "metal", "vulkan" or "cpu").

    ti.init prints to stdout, which may carry raw video: its chatter goes to stderr.
    """
    with contextlib.redirect_stdout(sys.stderr):
        return _init(arch, debug)


# ---- what compiling costs --------------------------------------------------------------------------
# Most of a start (and of the test suite) is Taichi compiling kernels. Two parts of it buy nothing on
# the CPU backend, measured on test_small.toml's first frame with an empty kernel cache (2-core VM):
# - Taichi's own IR optimizer ("advanced_optimization") before LLVM: 34.8 -> 17.9 s of CPU to compile,
#   and the live preset's step and render cost the same within noise (two A/B pairs), since LLVM's
#   -O3 after it does the same folding. Left on for the GPU backends (unmeasured there; SPIR-V has no
#   LLVM behind it). TI_ADVANCED_OPTIMIZATION=1 in the environment restores it.
# - the source position of every AST node, formatted with carets by textwrap in case that node fails
#   to compile: 3.5 of a warm start's 15 s. A plain "File, line, in kernel:" + the source line says
#   the same where it matters (a compile error); --debug keeps Taichi's full form.

def _plain_source_position(ctx, node) -> str:
    return (f'File "{ctx.file}", line {node.lineno + ctx.lineno_offset}, in {ctx.func.func.__name__}:\n'
            f"{ctx.src[node.lineno - 1]}\n")


def _cheaper_compiles(arch: str, debug: bool) -> dict:
    """ti.init options that make compiling cheaper, and the position formatter swapped in (see above)."""
    if not debug:
        try:
            from taichi.lang.ast import ast_transformer_utils as astu

            if hasattr(astu.ASTTransformerContext, "get_pos_info"):
                astu.ASTTransformerContext.get_pos_info = _plain_source_position
        except ImportError:  # another Taichi layout: keep its own
            pass
    if arch == "cpu" and "TI_ADVANCED_OPTIMIZATION" not in os.environ:
        return {"advanced_optimization": False}
    return {}


def _start(arch: str, debug: bool) -> str:
    ti.init(arch=getattr(ti, arch), default_fp=ti.f32, random_seed=0, debug=debug, **_cheaper_compiles(arch, debug))
    got = str(ti.lang.impl.current_cfg().arch).rsplit(".", 1)[-1]  # Taichi's own fallback shows here
    return "cpu" if got in ("x64", "arm64") else got


def _init(arch, debug):
    global _ARCH, _DEVICE
    if arch not in ARCHES:
        raise ValueError(f"arch must be one of {ARCHES}, got {arch!r}")
    if _ARCH is not None:
        if arch != "auto" and arch != _ARCH:
            # Taichi runs one arch per process; silently staying on it would hand a GPU request the CPU
            raise BackendError(f"arch {arch!r} requested, but Taichi already runs on {_ARCH!r} in this process "
                               "(ti.init happens once: ask for the arch before the first Simulation)")
        return _ARCH
    want = auto_choice() if arch == "auto" else arch
    if want == "cuda" and not has_cuda_driver():
        raise BackendError("arch 'cuda' requested, but no CUDA driver (libcuda) is installed on this machine; "
                           "use --arch auto, vulkan or cpu")
    if want == "metal" and sys.platform != "darwin":
        raise BackendError("arch 'metal' requested, but Metal exists only on macOS; use --arch auto, cuda, vulkan or cpu")
    vk_dev = None
    if want == "vulkan":
        vk_dev = taichi_vulkan_device(vulkan_devices())
        if vk_dev is None:
            raise BackendError("arch 'vulkan' requested, but the Vulkan loader found no device (install the GPU's "
                               "Vulkan driver; on Debian/Ubuntu mesa-vulkan-drivers gives the software llvmpipe); "
                               "use --arch auto or cpu")
    if want == "cpu":
        got = _start("cpu", debug)
    else:
        try:
            got = _start(want, debug)
        except Exception as e:
            if arch == want:
                raise BackendError(f"arch {want!r} requested, but Taichi could not start it: {e}") from None
            got = _start("cpu", debug)  # auto: a GPU that fails to start leaves the CPU
        if got != want and arch == want:
            raise BackendError(f"arch {want!r} requested, but Taichi found no usable {want} device "
                               "(it fell back to the CPU)")
    _ARCH = got
    if got == "vulkan" and vk_dev is not None:
        _DEVICE = f"{vk_dev.name} (Vulkan {vk_dev.api}, {'software' if vk_dev.software else vk_dev.kind})"
    elif got == "cpu":
        _DEVICE = f"{_cpu_name()}, {os.cpu_count()} threads"
    elif got == "cuda":
        _DEVICE = _cuda_name()
    else:
        _DEVICE = "Apple GPU" if got == "metal" else got
    return _ARCH


def _cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _cuda_name() -> str:
    """Device 0's name from the driver API (the device Taichi uses unless CUDA_VISIBLE_DEVICES says)."""
    try:
        cu = ctypes.CDLL(ctypes.util.find_library("cuda"))
        dev, buf = ctypes.c_int(), ctypes.create_string_buffer(256)
        if cu.cuInit(0) == 0 and cu.cuDeviceGet(ctypes.byref(dev), 0) == 0 and cu.cuDeviceGetName(buf, 256, dev) == 0:
            return buf.value.decode("utf-8", "replace")
    except (OSError, AttributeError, TypeError):
        pass
    return "CUDA device"


def current() -> str | None:
    """The arch in use, or None before :func:`init`."""
    return _ARCH


def device() -> str:
    """A line naming the device Taichi runs on ("" before :func:`init`)."""
    return _DEVICE


def describe() -> str:
    """``arch (device)`` for the stats and the progress line."""
    return f"{_ARCH} ({_DEVICE})" if _ARCH else "not started"
