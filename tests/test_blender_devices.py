"""Cycles device choice (``blender_scenes.devices``) against a stand-in for the Cycles preferences: what Blender
reports is mocked, so the selection order and the CPU fallback are checked where no Blender or GPU exists. The
real-GPU render is ``tests/test_blender_renderer.py::test_gpu_render_where_a_gpu_exists`` (skipped without one)."""

from types import SimpleNamespace

import pytest

from blender_scenes.devices import DEVICES, GPU_PREFERENCE, check_device, choose_device, fallback_message
from generator.config import RENDER_DEVICES, ConfigError, load_config


class FakePrefs:
    """Cycles' add-on preferences as bpy 5 exposes them, with a fixed device list per backend; backends in
    ``unknown`` raise as Blender does for an enum value its build lacks."""

    def __init__(self, devices: dict[str, list[str]], unknown: tuple[str, ...] = ()) -> None:
        self._by_type = devices
        self._unknown = unknown
        self._type = "NONE"
        cpu = [SimpleNamespace(type="CPU", name="Some CPU", use=True)]
        self.devices = cpu + [SimpleNamespace(type=t, name=n, use=False) for t, ns in devices.items() for n in ns]
        self.refreshed = []

    @property
    def compute_device_type(self) -> str:
        return self._type

    @compute_device_type.setter
    def compute_device_type(self, value: str) -> None:
        if value in self._unknown:
            raise TypeError(f"bpy_struct: item.attr = val: enum \"{value}\" not found in ('NONE', 'CUDA', 'OPTIX')")
        self._type = value

    def refresh_devices(self) -> None:
        self.refreshed.append(self._type)

    def get_devices_for_type(self, t: str) -> list:
        return [d for d in self.devices if d.type in (t, "CPU")]  # Cycles lists the CPU with every backend


def test_gpu_prefers_optix_then_cuda_and_enables_only_that_backend():
    prefs = FakePrefs({"CUDA": ["NVIDIA H100 80GB HBM3"], "OPTIX": ["NVIDIA H100 80GB HBM3"]})
    c = choose_device(prefs, "gpu")
    assert (c.backend, c.names, prefs.compute_device_type) == ("OPTIX", ("NVIDIA H100 80GB HBM3",), "OPTIX")
    assert [d.type for d in prefs.devices if d.use] == ["OPTIX"]  # no CPU + GPU hybrid
    no_optix = FakePrefs({"CUDA": ["NVIDIA T4"]})
    c = choose_device(no_optix, "GPU")
    assert (c.backend, c.names, c.tried) == ("CUDA", ("NVIDIA T4",), ("OPTIX: none",))
    amd = FakePrefs({"HIP": ["AMD Radeon PRO W7900"]}, unknown=("METAL",))
    assert choose_device(amd, "GPU").backend == "HIP"
    assert amd.refreshed == ["OPTIX", "CUDA", "HIP"]


def test_a_named_backend_is_the_only_one_tried():
    prefs = FakePrefs({"CUDA": ["NVIDIA A100"], "OPTIX": ["NVIDIA A100"]})
    assert choose_device(prefs, "cuda").backend == "CUDA"
    assert [d.type for d in prefs.devices if d.use] == ["CUDA"]
    assert choose_device(FakePrefs({"OPTIX": ["x"]}), "HIP").backend == "CPU"


def test_no_gpu_falls_back_to_the_cpu_with_a_line_naming_what_was_tried():
    prefs = FakePrefs({}, unknown=("METAL", "ONEAPI"))
    c = choose_device(prefs, "GPU")
    assert c.backend == "CPU" and len(c.names) == 1
    assert [t.split(":")[0] for t in c.tried] == list(GPU_PREFERENCE)
    msg = fallback_message("gpu", c)
    assert msg.startswith("render.device GPU: no Cycles GPU device found (OPTIX: none; CUDA: none; HIP: none; METAL: ")
    assert msg.endswith(f"rendering on the CPU ({c.names[0]})")
    assert choose_device(prefs, "CPU").backend == "CPU"


def test_device_values_and_the_config_agree():
    assert RENDER_DEVICES == DEVICES  # the generator may not import blender_scenes: the two lists must match
    assert check_device("optix") == "OPTIX"
    with pytest.raises(ValueError, match="unknown device 'tpu'"):
        check_device("tpu")
    assert load_config("tiny", ['render.device="gpu"']).render.device == "gpu"
    with pytest.raises(ConfigError, match="render.device must be one of"):
        load_config("tiny", ['render.device="tpu"'])
