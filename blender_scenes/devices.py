"""Which Cycles device renders: the choice among what Blender's Cycles preferences report (no bpy import here).

``render.device`` (``generator.config``, reaching the renderer as ``spec.render.device``):

* ``"CPU"``: the CPU.
* ``"GPU"``: the first GPU backend with a device, in the order of ``GPU_PREFERENCE`` -- OptiX (NVIDIA RTX, fastest
  for path tracing), then CUDA, then HIP (AMD), Metal (Apple), oneAPI (Intel).
* a backend by name (``"OPTIX"``, ``"CUDA"``, ``"HIP"``, ``"METAL"``, ``"ONEAPI"``): that one only.

When nothing is found the scene renders on the CPU and ``fallback_message`` is printed (once per renderer and
request). ``choose_device`` takes the Cycles add-on preferences as an argument (``bpy.context.preferences.addons
["cycles"].preferences``: ``compute_device_type``, ``refresh_devices()``, ``get_devices_for_type(t)``, ``devices``
with ``type`` / ``name`` / ``use``), so the choice is testable with a stand-in where no Blender or GPU exists.
"""

from __future__ import annotations

import platform
from dataclasses import dataclass

__all__ = ["DEVICES", "GPU_KINDS", "GPU_PREFERENCE", "DeviceChoice", "check_device", "choose_device", "cpu_name",
           "fallback_message"]

GPU_KINDS = ("CUDA", "OPTIX", "HIP", "ONEAPI", "METAL")
#: The backends ``"GPU"`` tries, in order.
GPU_PREFERENCE = ("OPTIX", "CUDA", "HIP", "METAL", "ONEAPI")
#: Every accepted ``device`` value (any letter case).
DEVICES = ("CPU", "GPU", *GPU_KINDS)


@dataclass(frozen=True)
class DeviceChoice:
    """backend: ``"CPU"`` or the GPU backend enabled. names: the devices that render (Cycles' names).
    tried: the backends probed (with what each reported, e.g. ``"OPTIX: none"``)."""

    backend: str
    names: tuple[str, ...]
    tried: tuple[str, ...] = ()


def check_device(device: str) -> str:
    """The canonical (upper-case) device, or ``ValueError`` naming the accepted ones."""
    d = str(device).upper()
    if d not in DEVICES:
        raise ValueError(f"unknown device {device!r}: one of {list(DEVICES)} (any case)")
    return d


def choose_device(prefs, requested: str) -> DeviceChoice:
    """Enable the requested device in the Cycles preferences ``prefs`` and say what renders (module docstring).

    For a GPU backend with devices, only that backend's devices get ``use = True`` (the CPU is not added as a
    hybrid device); nothing found: ``DeviceChoice("CPU", ...)``, and the caller sets ``cycles.device = "CPU"``.
    """
    req = check_device(requested)
    if req == "CPU":
        return DeviceChoice("CPU", (cpu_name(),))
    tried = []
    for backend in GPU_PREFERENCE if req == "GPU" else (req,):
        try:
            prefs.compute_device_type = backend
            prefs.refresh_devices()
            found = [d for d in prefs.get_devices_for_type(backend) if d.type == backend]
        except Exception as e:  # a backend this Blender build does not know (e.g. METAL on Linux), driver errors
            tried.append(f"{backend}: {type(e).__name__}: {e}")
            continue
        if not found:
            tried.append(f"{backend}: none")
            continue
        for d in prefs.devices:
            d.use = d.type == backend
        return DeviceChoice(backend, tuple(str(d.name) for d in found), tuple(tried))
    return DeviceChoice("CPU", (cpu_name(),), tuple(tried))


def fallback_message(requested: str, choice: DeviceChoice) -> str:
    """The line printed when a GPU was asked for and the CPU renders."""
    return (f"render.device {check_device(requested)}: no Cycles GPU device found ({'; '.join(choice.tried)}): "
            f"rendering on the CPU ({choice.names[0]})")


def cpu_name() -> str:
    """The CPU's model name (``/proc/cpuinfo`` on Linux), else ``platform.processor()``, else ``"CPU"``."""
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "CPU"
