"""The Blender/Cycles adapter: ``BlenderRenderer.render(spec) -> dict[str, np.ndarray]``. The only module that
imports ``bpy``.

One renderer per process (bpy is one global Blender state). It starts from an empty factory scene once, keeps
the render settings, the two view layers and the camera, and per scene builds the box, world, lights and
objects from the ``SceneSpec``, renders every view by moving only the camera (``use_persistent_data`` keeps the
synced Cycles scene, BVH and textures between the views), reads the passes back from one multilayer EXR per view
(on an extraction thread, while the next view renders: bpy releases the GIL in the render call), and deletes
everything it created. The EXR round trip stays because bpy 5.0.1 without a UI hands no pixels over otherwise
(checked: the ``Render Result`` image has no pixels, a compositor Viewer node makes no image in background mode);
writing a 640x480 aux EXR costs ~20 ms of the render call, reading it ~15 ms on the thread.

Pass layout (one render call per view, both view layers written to one multilayer EXR)
    ``rgb``  full samples (``scene.cycles.samples``), adaptive sampling, OpenImageDenoise: Combined only
             (channels ``rgb.Combined.{R,G,B,A}``; Cycles adds ``rgb.Noisy Image`` when denoising).
    ``aux``  ``view_layer.samples = 1``, no denoising, every surface overridden by a black emission material:
             ``aux.Depth.Z``, ``aux.Object Index.X``, ``aux.UV.{U,V,A}``, ``aux.Normal.{X,Y,Z}``. Cycles writes
             Depth and Object Index from the first sample only and accumulates UV / Normal over samples
             (``kernel/film/data_passes.h``), so with one sample and a pixel filter of width 0.01 px every aux
             value is that of the single ray through the pixel centre: the exact quantity the numpy rasteriser
             (``generator.core.raster``) computes. With the emission override the camera ray's hit ends the path, so
             the layer costs ~0.05 s per 640x480 view on 2 CPU cores (~0.45 s with the real materials).
    The EXR is written in the legacy single-part interleaved layout: bpy 5.0.1's default multi-part writer fails
    whenever the pixel aspect is not 1 (fx != fy).

Anti-aliasing (``filter_width``)
    Cycles' pixel filter width is a scene setting shared by all view layers (``spec.render.filter_width``; the
    config's default ``render.filter_width = 1.5``). ``filter_width = 0.01`` point-samples the RGB too: every RGB
    sample goes through the pixel centre, so silhouettes and textures are aliased (no sub-pixel coverage blending,
    visible as stair-steps on edges), but RGB, mask, depth and UV agree pixel for pixel, which keeps per-pixel
    re-texturing through the UV pass exact. A larger width (e.g. 1.5, Blender's Blackman-Harris default) gives
    anti-aliased, camera-like RGB; then each view takes two render calls (``rgb`` with the wide filter, then ``aux``
    with 1 sample and the 0.01 px filter, re-using the synced scene), which measured no slower (the second call's
    overhead is a few ms at 640x480): the aux passes are identical in both modes, only silhouette / texture pixels
    of the RGB change.

Memory
    Everything a scene creates is deleted after it (plus ``orphans_purge``), and Cycles' persistent session is
    freed between scenes (kept across scenes it grew by ~70 KB per scene); within a scene the views share it.

Colour
    The EXR's Combined pass is scene-linear Rec.709; ``rgb`` is converted to display sRGB in numpy with the plain
    sRGB OETF (``blender_scenes.exr.linear_to_srgb8``), i.e. Blender's 'Standard' view transform, no AgX/Filmic
    tone curve; values above 1 clip.

``px_count_all`` is not rendered: each object's canonical mesh is rasterised alone with ``generator.core.raster``
(its exact coverage masks, milliseconds; on the extraction thread) using ``T_cam_obj = inv(T_world_cam) @ T_world_obj``.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import shutil
import sys
import tempfile
import time
import weakref
from collections import OrderedDict
from concurrent.futures import Future, ThreadPoolExecutor, wait

import bpy
import numpy as np

from blender_scenes.build import SceneBuilder, _matrix
from blender_scenes.camera import SENSOR_WIDTH_MM, blender_intrinsics, blender_matrix_world
from blender_scenes.devices import DeviceChoice, check_device, choose_device, cpu_name, fallback_message
from blender_scenes.exr import cycles_times, linear_to_srgb8, read_multilayer_exr
from generator.core.conventions import invert_T, transform_points
from generator.core.raster import unoccluded_pixel_counts
from generator.core.spec import SceneSpec, empty_render_output

__all__ = ["EXACT_FILTER_WIDTH", "BlenderRenderer"]

#: Blender's minimum pixel filter width (px): samples land within +-0.005 px of the pixel centre.
EXACT_FILTER_WIDTH = 0.01
#: Cycles' "no surface" value in the Depth pass (checked on bpy 5.0.1).
_Z_MISS = 1e9
_ACTIVE: weakref.ref | None = None  # the one open renderer of this process


class BlenderRenderer(SceneBuilder):
    """Cycles renderer implementing the renderer contract of ``generator.core.spec``.

    Every Cycles setting of a scene comes with the scene, in ``spec.render`` (``RenderSettings``: samples, adaptive
    threshold, denoising, bounces, seed, ``filter_width``, ``device``), which ``generator.core.scene`` fills from the
    config's ``render`` section: a new setting is a field of the config, of ``RenderSettings`` and a line here.
    ``device``: ``"CPU"``, ``"GPU"`` (OptiX, then CUDA, HIP, Metal, oneAPI: the first with a device) or one GPU
    backend (``"CUDA"``, ``"OPTIX"``, ...), any case (``blender_scenes.devices``); a GPU is used when Cycles finds one,
    otherwise the CPU renders and one line says so (stderr). ``filter_width``: the RGB's pixel filter width in pixels
    (module docstring): ``EXACT_FILTER_WIDTH`` (0 means the same) point-samples the RGB, one render call per view;
    larger gives anti-aliased RGB, two calls per view.

    Args (the process's resources, not the scene's: no pixel depends on them):
        threads: CPU render threads, 0 = all cores.
        tmp_dir: parent folder for the per-view EXR files (a private subfolder is made and removed on close).
        quiet: silence Blender's per-render stdout lines.

    Attributes:
        extract_on_thread: True (default): a view's passes are extracted on the extraction thread while the next
            view renders; False: before it (``make bench-render``'s old pipeline). The same arrays either way.
        last_timings: seconds spent in the last ``render``: ``build`` (scene construction in bpy), ``render``
            (the ``bpy.ops.render.render`` calls: Cycles sync + path tracing + denoising + writing the EXR),
            ``extract`` (reading the EXRs, converting passes) and ``raster`` (``px_count_all``), both on the
            renderer's extraction thread while the next view renders, ``extract_wait`` (waiting for that thread
            after the last view), ``cleanup`` (deleting the scene's data blocks) and ``total`` (wall time of
            ``render``); plus Cycles' own
            statistics from the EXR headers (10 ms resolution, part of ``render``): ``cycles_sync`` and
            ``cycles_path_trace`` (sample rendering, summed over view layers).
        last_device: ``"CPU"`` or the GPU backend the last scene rendered on; ``last_device_names`` its devices'
            names (recorded with ``versions()`` in a shard manifest's ``software``); ``filter_width`` the last
            scene's.
    """

    def __init__(
        self,
        *,
        threads: int = 0,
        tmp_dir: str | os.PathLike | None = None,
        quiet: bool = True,
    ) -> None:
        global _ACTIVE
        other = _ACTIVE() if _ACTIVE is not None else None
        if other is not None and not other._closed:
            raise RuntimeError("another BlenderRenderer is open in this process (bpy is one global state): close it")
        self.threads = int(threads)
        self.filter_width = EXACT_FILTER_WIDTH  # the last scene's (spec.render.filter_width)
        self._pool: ThreadPoolExecutor | None = None  # the extraction thread (started by the first render)
        self.extract_on_thread = True  # False: each view's passes are extracted before the next view renders
        self.quiet = bool(quiet)
        self._tmp = tempfile.mkdtemp(prefix="blender_render_", dir=None if tmp_dir is None else str(tmp_dir))
        # Removes the folder on close(), on garbage collection or at interpreter exit, whichever comes first.
        self._rm_tmp = weakref.finalize(self, shutil.rmtree, self._tmp, True)
        self._closed = False
        self._created: list[bpy.types.ID] = []  # data blocks of the current scene, deleted by _cleanup
        self._images: dict[str, bpy.types.Image] = {}
        # Canonical meshes as numpy arrays, by path (+ mtime, size), least recently used dropped first once the
        # arrays exceed _MESH_CACHE_BYTES: a dataset re-uses its objects across scenes, and parsing an OBJ costs
        # more than building the Blender mesh from arrays. Blender meshes themselves are rebuilt every scene.
        self._mesh_cache: OrderedDict[str, tuple] = OrderedDict()
        self._mesh_cache_bytes = 0
        self._device_choices: dict[str, DeviceChoice] = {}  # per request: what it found (probed once)
        self.last_timings: dict[str, float] = {}
        self.last_device = "CPU"
        self.last_device_names: tuple[str, ...] = (cpu_name(),)
        # Setting up Cycles probes the GPU drivers and prints e.g. "CUEW initialization failed" without CUDA;
        # a missing GPU is reported by _select_device when one is asked for.
        with _stdout_silenced(self.quiet):
            self._setup()
        _ACTIVE = weakref.ref(self)

    # ------------------------------------------------------------------------------------------------ lifecycle
    def _setup(self) -> None:
        bpy.ops.wm.read_factory_settings(use_empty=True)
        scene = bpy.context.scene
        self._scene = scene
        scene.render.engine = "CYCLES"
        scene.render.use_persistent_data = True  # views of one scene re-use the synced Cycles scene and BVH
        scene.render.resolution_percentage = 100
        scene.render.use_compositing = False  # the raw render result goes to the file
        scene.render.use_sequencer = False
        scene.render.film_transparent = False
        if self.threads > 0:
            scene.render.threads_mode = "FIXED"
            scene.render.threads = self.threads
        else:
            scene.render.threads_mode = "AUTO"
        # Only Blender-written 8-bit images would use this; we convert in numpy with the same curve.
        scene.view_settings.view_transform = "Standard"
        scene.view_settings.look = "None"
        scene.view_settings.exposure = 0.0
        scene.view_settings.gamma = 1.0
        im = scene.render.image_settings
        im.media_type = "MULTI_LAYER_IMAGE"  # bpy 5.0: file_format then reads 'OPEN_EXR_MULTILAYER'
        im.color_depth = "32"  # full float: depth in metres, exact object indices
        im.exr_codec = "NONE"  # temporary files: no time spent compressing
        # bpy 5.0.1 writes multilayer EXRs as multi-part files by default, and that writer fails ("Error writing
        # render result, Success") whenever pixel_aspect_x/y != 1, i.e. whenever fx != fy (checked). The legacy
        # single-part interleaved layout writes fine with any pixel aspect.
        im.use_exr_interleave = True
        cyc = scene.cycles
        cyc.device = "CPU"
        cyc.use_animated_seed = False
        cyc.denoiser = "OPENIMAGEDENOISE"
        cyc.pixel_filter_type = "BLACKMAN_HARRIS"
        cyc.filter_width = self.filter_width

        rgb = scene.view_layers[0]
        rgb.name = "rgb"
        aux = scene.view_layers.new("aux")
        for vl in (rgb, aux):
            vl.use_pass_combined = True  # Cycles always writes Combined anyway
            vl.use_pass_z = vl.use_pass_object_index = vl.use_pass_uv = vl.use_pass_normal = False
            vl.cycles.denoising_store_passes = False
        rgb.samples = 0  # 0 = the scene's sample count
        aux.samples = 1
        aux.cycles.use_denoising = False
        aux.use_pass_z = aux.use_pass_object_index = aux.use_pass_uv = aux.use_pass_normal = True
        # Every surface of the aux layer is black emission: the camera ray's hit writes the data passes and the
        # path ends there (no BSDF, no light sampling, no bounces), so the layer costs ~0.05 s per 640x480 view
        # instead of ~0.45 s (measured on 2 cores). Depth / index / UV are unchanged (bit-identical); the Normal
        # pass becomes the interpolated shading normal sd->N itself, whereas a BSDF's normal is bent towards
        # the viewer at grazing angles (Cycles' ensure_valid_specular_reflection), i.e. depends on the view.
        aux.material_override = _aux_override_material()
        self._rgb_layer, self._aux_layer = rgb, aux

        cam = bpy.data.cameras.new("camera")
        cam_obj = bpy.data.objects.new("camera", cam)
        scene.collection.objects.link(cam_obj)
        scene.camera = cam_obj
        self._cam, self._cam_obj = cam, cam_obj

    def versions(self) -> dict[str, str]:
        """Software versions for a shard manifest (``generator.run.shard`` records them)."""
        return {
            "renderer": "blender_scenes.BlenderRenderer (Cycles)",
            "bpy": bpy.app.version_string,
            "cycles_device": self.last_device,
            "cycles_device_names": ", ".join(self.last_device_names),
            "filter_width": f"{self.filter_width:g}",
        }

    def close(self) -> None:
        """Delete the scene's data and the temporary folder. The renderer cannot be used afterwards."""
        if self._closed:
            return
        with contextlib.suppress(Exception):
            self._cleanup()
        if self._pool is not None:
            self._pool.shutdown(wait=True)
            self._pool = None
        self._rm_tmp()
        self._mesh_cache.clear()
        self._mesh_cache_bytes = 0
        self._closed = True

    def __enter__(self) -> BlenderRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        with contextlib.suppress(Exception):
            self.close()

    # ----------------------------------------------------------------------------------------------------- render
    def render(self, spec: SceneSpec) -> dict[str, np.ndarray]:
        """Render every view of ``spec``.

        Returns, with V views, H x W pixels and I = ``len(spec.objects)`` instances:

        - ``rgb``          (V, H, W, 3) uint8    display sRGB (sRGB OETF of the linear Combined pass)
        - ``depth``        (V, H, W) float32     planar camera z in metres, 0 where nothing is hit
        - ``instance``     (V, H, W) uint16      ``inst_id`` of the visible object, 0 = box / background
        - ``uv``           (V, H, W, 2) float32  the visible object's mesh UV (u, v), 0 off objects
        - ``normal``       (V, H, W, 3) float32  unit shading normal in the OpenCV camera frame, 0 where no surface
        - ``px_count_all`` (V, I) int32          pixels instance i covers when rendered alone (occluders removed)
        """
        if self._closed:
            raise RuntimeError("BlenderRenderer is closed")
        t_start = time.perf_counter()
        cam = spec.camera
        K = np.asarray(cam.K, dtype=np.float64)
        H, W = int(cam.height), int(cam.width)
        T_world_cam = np.asarray(cam.T_world_cam, dtype=np.float64).reshape(-1, 4, 4)
        V, n_obj = len(T_world_cam), len(spec.objects)
        inst_ids = [int(o.inst_id) for o in spec.objects]
        if len(set(inst_ids)) != n_obj or any(not 0 < i < 65536 for i in inst_ids):
            raise ValueError(f"inst_ids must be unique in 1..65535, got {inst_ids}")
        intr = blender_intrinsics(K, W, H, SENSOR_WIDTH_MM)
        timings = dict.fromkeys(("build", "render", "extract", "raster", "extract_wait", "cleanup", "cycles_sync",
                                 "cycles_path_trace"), 0.0)
        out = empty_render_output(V, H, W, n_obj)
        if self._pool is None:
            self._pool = ThreadPoolExecutor(1, thread_name_prefix="blender-extract")
        jobs: list[Future] = []
        try:
            t0 = time.perf_counter()
            self._cleanup()  # in case a previous render raised half-way
            self._apply_settings(spec, intr)
            meshes = self._build_scene(spec)
            timings["build"] = time.perf_counter() - t0
            for v in range(V):
                # A per-view seed decorrelates the noise of the views; derived from the spec's seed only.
                self._scene.cycles.seed = int((int(spec.render.seed) + v) % 2**31)
                self._cam_obj.matrix_world = _matrix(blender_matrix_world(T_world_cam[v]))
                t0 = time.perf_counter()
                paths = self._render_view(v)
                timings["render"] += time.perf_counter() - t0
                # The EXRs are read, converted and px_count_all counted on the extraction thread while the next
                # view renders (bpy releases the GIL during the render call); the same arithmetic, so the same bits.
                job = (self._pool.submit if self.extract_on_thread else _run_now)(
                    self._finish_view, paths, spec, meshes, T_world_cam[v], out, v)
                jobs.append(job)
            t0 = time.perf_counter()
            for job in jobs:  # in view order
                for key, t in job.result().items():
                    timings[key] += t
            timings["extract_wait"] = time.perf_counter() - t0
        finally:
            wait(jobs)  # nothing reads the scene's files any more
            t0 = time.perf_counter()
            self._cleanup()
            timings["cleanup"] = time.perf_counter() - t0
        timings["total"] = time.perf_counter() - t_start
        self.last_timings = timings
        unknown = set(np.unique(out["instance"]).tolist()) - {0, *inst_ids}
        if unknown:
            raise RuntimeError(f"instance pass holds ids {sorted(unknown)} that are not in the spec")
        return out

    # ------------------------------------------------------------------------------------------------- settings
    def _apply_settings(self, spec: SceneSpec, intr) -> None:
        scene, cyc, rs = self._scene, self._scene.cycles, spec.render
        self.last_device = self._select_device(rs.device)
        if not rs.filter_width >= 0:
            raise ValueError(f"filter_width must be >= 0 (0: point-sampled RGB), got {rs.filter_width}")
        self.filter_width = max(EXACT_FILTER_WIDTH, float(rs.filter_width))  # Blender's minimum; 0 means that
        cyc.samples = max(1, int(rs.samples))
        cyc.use_adaptive_sampling = rs.adaptive_threshold > 0
        if rs.adaptive_threshold > 0:
            cyc.adaptive_threshold = float(rs.adaptive_threshold)
            cyc.adaptive_min_samples = 0  # automatic
        cyc.use_denoising = bool(rs.denoise)
        self._rgb_layer.cycles.use_denoising = bool(rs.denoise)
        cyc.max_bounces = int(rs.max_bounces)
        scene.render.resolution_x, scene.render.resolution_y = intr.resolution_x, intr.resolution_y
        scene.render.pixel_aspect_x, scene.render.pixel_aspect_y = intr.pixel_aspect_x, intr.pixel_aspect_y
        cam = self._cam
        cam.type = "PERSP"
        cam.sensor_fit = intr.sensor_fit
        cam.sensor_width = intr.sensor_width_mm
        cam.lens_unit = "MILLIMETERS"
        cam.lens = intr.lens_mm
        cam.shift_x, cam.shift_y = intr.shift_x, intr.shift_y
        cam.clip_start, cam.clip_end = float(spec.camera.clip_near), float(spec.camera.clip_far)

    def _select_device(self, requested: str) -> str:
        """Set Cycles' device for a scene that asks for ``requested`` (``blender_scenes.devices``); the first time a
        GPU request finds none, print one line and render on the CPU."""
        req = check_device(requested)
        cyc = self._scene.cycles
        if req not in self._device_choices:
            choice = choose_device(bpy.context.preferences.addons["cycles"].preferences, req)
            self._device_choices[req] = choice
            if req != "CPU" and choice.backend == "CPU":
                print(fallback_message(req, choice), file=sys.stderr, flush=True)
        choice = self._device_choices[req]
        if choice.backend != "CPU":
            prefs = bpy.context.preferences.addons["cycles"].preferences
            if prefs.compute_device_type != choice.backend:  # another request switched the backend since
                choose_device(prefs, choice.backend)
        self.last_device_names = choice.names
        if choice.backend == "CPU":
            cyc.device = "CPU"
            cyc.denoising_use_gpu = False
            return "CPU"
        cyc.device = "GPU"
        cyc.denoising_use_gpu = True
        return choice.backend

    # ---------------------------------------------------------------------------------------------------- build
    def _render_view(self, v: int) -> list[str]:
        """Render the current camera; returns the EXR files holding the passes of both view layers."""
        cyc = self._scene.cycles
        if self.filter_width <= EXACT_FILTER_WIDTH:
            calls = [((self._rgb_layer, self._aux_layer), EXACT_FILTER_WIDTH)]
        else:  # anti-aliased RGB: the aux layer needs its own call with the pixel-centre filter
            calls = [((self._rgb_layer,), self.filter_width), ((self._aux_layer,), EXACT_FILTER_WIDTH)]
        paths = []
        for c, (layers, width) in enumerate(calls):
            for vl in (self._rgb_layer, self._aux_layer):
                vl.use = vl in layers
            cyc.filter_width = width
            path = os.path.join(self._tmp, f"view{v:03d}_{c}.exr")
            self._scene.render.filepath = path
            with _stdout_silenced(self.quiet):
                result = bpy.ops.render.render(write_still=True)
            if "FINISHED" not in result or not os.path.exists(path):
                raise RuntimeError(f"Cycles render failed ({result}); no file at {path}")
            paths.append(path)
        return paths

    def _finish_view(self, paths: list[str], spec: SceneSpec, meshes: list, T_world_cam: np.ndarray, out: dict,
                     v: int) -> dict[str, float]:
        """On the extraction thread: view ``v``'s EXRs into ``out`` (removed after), its ``px_count_all``; returns
        the seconds it took and Cycles' statistics from the EXR headers."""
        t0 = time.perf_counter()
        stats = {"cycles_sync": 0.0, "cycles_path_trace": 0.0}
        passes: dict[str, np.ndarray] = {}
        for path in paths:
            header: dict = {}
            try:
                passes.update(read_multilayer_exr(path, header))
            finally:
                os.remove(path)
            for k, t in cycles_times(header).items():
                stats[f"cycles_{k}"] += t
        self._extract(passes, T_world_cam, out, v)
        t1 = time.perf_counter()
        cam = spec.camera
        T_cam_world = invert_T(T_world_cam)
        alone = [(transform_points(T_cam_world @ np.asarray(o.T_world_obj, dtype=np.float64), Vo), Fo)
                 for o, (Vo, Fo) in zip(spec.objects, meshes, strict=True)]
        out["px_count_all"][v] = unoccluded_pixel_counts(alone, np.asarray(cam.K, dtype=np.float64), int(cam.height),
                                                         int(cam.width), near=float(cam.clip_near))
        return {**stats, "extract": t1 - t0, "raster": time.perf_counter() - t1}

    def _extract(self, passes: dict[str, np.ndarray], T_world_cam: np.ndarray, out: dict, v: int) -> None:
        try:
            combined = passes["rgb.Combined"]
            z = passes["aux.Depth"][..., 0]
            index = passes["aux.Object Index"][..., 0]
            uv = passes["aux.UV"][..., :2]
            n_world = passes["aux.Normal"]
        except KeyError as e:
            raise RuntimeError(f"pass {e} missing from the EXR (have {sorted(passes)})") from None
        hit = np.isfinite(z) & (z < _Z_MISS)
        out["depth"][v] = np.where(hit, z, 0.0)
        inst = np.where(hit, np.rint(index), 0.0).astype(np.uint16)
        out["instance"][v] = inst
        on_obj = inst > 0
        out["uv"][v] = np.where(on_obj[..., None], uv, 0.0)
        # Cycles' Normal pass is in world space: n_cam = R_world_cam^T n_world, i.e. row vectors @ R_world_cam.
        n = n_world.astype(np.float64) @ T_world_cam[:3, :3]
        norm = np.linalg.norm(n, axis=-1, keepdims=True)
        ok = hit[..., None] & (norm > 1e-6)
        out["normal"][v] = np.where(ok, n / np.where(ok, norm, 1.0), 0.0)
        out["rgb"][v] = linear_to_srgb8(combined[..., :3])

    # ---------------------------------------------------------------------------------------------------- cleanup
    def _cleanup(self) -> None:
        """Delete every data block this scene created (objects, meshes, materials, images, lights, world)."""
        if self._scene.world is not None and self._scene.world in self._created:
            self._scene.world = None
        alive = [idb for idb in self._created if _alive(idb)]
        self._created.clear()
        self._images.clear()
        if alive:
            bpy.data.batch_remove(alive)
        # Anything left without users (node groups, embedded copies) goes too, so memory stays flat.
        bpy.data.orphans_purge(do_local_ids=True, do_linked_ids=True, do_recursive=True)
        # Cycles' persistent session outlives the scene and grew by ~70 KB per scene when kept across scenes
        # (bench.memcheck, bpy 5.0.1); switching persistent data off frees it (RE_FreePersistentData via
        # the property's update) and the next scene starts a fresh session, costing ~0.1 s on its first view.
        # Within a scene the views still share one session.
        if self._scene.render.use_persistent_data:
            self._scene.render.use_persistent_data = False
            self._scene.render.use_persistent_data = True


# -------------------------------------------------------------------------------------------------------- helpers
def _aux_override_material() -> bpy.types.Material:
    mat = bpy.data.materials.new("aux_override")
    mat.use_fake_user = True  # survives orphans_purge between scenes
    if mat.node_tree is None:  # bpy < 5.0
        mat.use_nodes = True
    nt = mat.node_tree
    for n in list(nt.nodes):
        if n.bl_idname != "ShaderNodeOutputMaterial":
            nt.nodes.remove(n)
    out = next(n for n in nt.nodes if n.bl_idname == "ShaderNodeOutputMaterial")
    em = nt.nodes.new("ShaderNodeEmission")
    em.inputs["Color"].default_value = (0.0, 0.0, 0.0, 1.0)
    em.inputs["Strength"].default_value = 0.0
    nt.links.new(em.outputs["Emission"], out.inputs["Surface"])
    return mat


def _run_now(fn, *args) -> Future:
    """``fn(*args)`` here, as a finished future (``extract_on_thread = False``; its error is raised at once)."""
    job: Future = Future()
    job.set_result(fn(*args))
    return job


def _alive(idb: bpy.types.ID) -> bool:
    try:
        idb.name  # noqa: B018 - raises ReferenceError once the data block is gone
        return True
    except ReferenceError:
        return False


@contextlib.contextmanager
def _stdout_silenced(enabled: bool):
    """Point file descriptor 1 at /dev/null (Blender's C code prints one status line per render)."""
    if not enabled:
        yield
        return
    sys.stdout.flush()
    libc = ctypes.CDLL(None)
    saved = os.dup(1)
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        yield
    finally:
        libc.fflush(None)  # C stdio buffers must drain into /dev/null, not into the restored stdout
        os.dup2(saved, 1)
        os.close(saved)
        os.close(devnull)
