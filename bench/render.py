"""``make bench-render``: the render pipeline's CPU work outside Cycles' path tracing, old vs new, side by side.

    python -m bench.render [--width 640 --height 480 --samples 16 --objects 5 --views 4 --scenes 2]
                           [--device gpu] [--assume-path-trace 1.0] [--pipeline both|old|new]

Renders one real shard (embedded assets, PyBullet settling, Blender/Cycles, annotation, writing on the writer's
thread) into a temporary folder twice in one process, after a warm-up view (Cycles loads its kernels on the first
render of a process), with two fresh datasets of identical scenes (the shards' files are compared):

* ``old``: each scene is sampled and settled in the render process right before it renders (``render_shard(...,
  prefetch=False)``), and each view's passes are extracted before the next view renders
  (``BlenderRenderer.extract_on_thread = False``);
* ``new`` (the default pipeline): the next scene is planned in the helper process while this one renders
  (``generator.run.prefetch``), each view's passes are read on the renderer's extraction thread while the next
  view renders.

Per frame it prints the render process's wall time outside ``cycles_path_trace_s`` (what a GPU does not speed up:
the goal is at most 0.2 s at 640x480 with 5-10 objects), the CPU seconds of each stage and where it ran (the
render process's main thread, the helper, the extraction thread, the writer thread), the fraction of that work
done off the main thread (overlapped with path tracing), and the throughput a GPU with ``--assume-path-trace`` s
of path tracing per frame could reach: ``1 / max(path trace, outside)`` frames/s (the bound with two workers per
GPU, each one's CPU work hidden behind the other's path tracing) and ``1 / (path trace + outside)`` for one worker.
``--device``: ``render.device`` (CPU by default; ``gpu`` = OptiX, then CUDA, HIP, Metal, oneAPI, falling back to the
CPU with a printed line); the device that rendered is named as the manifest's ``software`` records it.
"""

from __future__ import annotations

import os
import resource
import tempfile
import time
from pathlib import Path

from bench import render_size_parser

PIPELINES = {"old": {"prefetch": False, "extract_on_thread": False}, "new": {"prefetch": True,
                                                                            "extract_on_thread": True}}


def main(argv: list[str] | None = None) -> None:
    ap = render_size_parser(__doc__, width=640, height=480, samples=16, objects=5, views=4)
    ap.add_argument("--scenes", type=int, default=2)
    ap.add_argument("--cache", default="data/cache", help="asset cache (prepared meshes are reused)")
    ap.add_argument("--device", default="CPU", help="render.device: CPU, GPU (the first backend found), OPTIX, CUDA...")
    ap.add_argument("--assume-path-trace", type=float, default=1.0, metavar="S",
                    help="path-tracing seconds per frame of the GPU to project the throughput for (default 1.0)")
    ap.add_argument("--pipeline", choices=("both", "old", "new"), default="both",
                    help="old (no prefetch, extraction between views), new, or both side by side")
    args = ap.parse_args(argv)

    from generator.cli import make_renderer
    from generator.config import load_config
    from generator.formats.shards import open_dataset
    from generator.run.dataset import open_or_create_dataset
    from generator.run.prefetch import plan_scene
    from generator.run.shard import render_shard

    fx = 572.4 * args.width / 640
    cfg = load_config("default", [
        f"camera.width={args.width}", f"camera.height={args.height}", f"camera.fx={fx}", f"camera.fy={fx}",
        f"render.samples={args.samples}", f"scene.objects_per_scene=[{args.objects}, {args.objects}]",
        f"scene.views_per_scene={args.views}", f"scene.scenes_per_shard={args.scenes}",
        f'assets.cache="{args.cache}"', "assets.max_objects=40", f'render.device="{args.device}"',
    ])
    modes = ("old", "new") if args.pipeline == "both" else (args.pipeline,)
    runs, files = {}, {}
    print(f"load before: {_load()}")
    with tempfile.TemporaryDirectory() as tmp:
        renderer = make_renderer(cfg)
        for i, mode in enumerate(modes):
            root = Path(tmp) / f"ds-{mode}"
            ctx = open_or_create_dataset(root, cfg, progress=True)
            if i == 0:  # warm-up: one view (Cycles loads its kernels on the first render of a process)
                spec = plan_scene(ctx, 1, 0).spec
                spec.camera.T_world_cam = spec.camera.T_world_cam[:1]
                renderer.render(spec)
            renderer.extract_on_thread = PIPELINES[mode]["extract_on_thread"]
            t0 = time.perf_counter()
            path = render_shard(ctx, 0, renderer, prefetch=PIPELINES[mode]["prefetch"])
            runs[mode] = (time.perf_counter() - t0, open_dataset(root).shard(0).manifest)
            files[mode] = {p.relative_to(path).as_posix(): p.read_bytes() for p in sorted(path.rglob("*"))
                           if p.is_file() and p.name != "manifest.json"}
        renderer.close()
    print(f"load after: {_load()}")
    m = next(iter(runs.values()))[1]
    sw = m.get("software", {})
    print(f"\nreference: {args.width}x{args.height}, {args.samples} samples, denoised, {args.objects} objects, "
          f"{args.views} views x {args.scenes} scenes = {m['num_frames']} frames per run; requested device "
          f"{args.device}, rendered on {sw.get('cycles_device', '?')} ({sw.get('cycles_device_names', '?')})")
    rows = {mode: _stages(wall, man, PIPELINES[mode]["extract_on_thread"]) for mode, (wall, man) in runs.items()}
    _table(rows, args.assume_path_trace)
    if len(files) == 2:
        same = files["old"] == files["new"]
        print(f"\nold and new shards: {'identical' if same else 'DIFFERENT'} ({len(files['new'])} files but "
              "manifest.json)")
    print(f"peak RSS: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")


def _load() -> str:
    return "load average " + " ".join(f"{x:.2f}" for x in os.getloadavg()) + f", {os.cpu_count()} CPUs"


def _stages(wall: float, m: dict, on_thread: bool) -> dict[str, tuple[float, str]]:
    """Per-frame seconds of each stage and where it ran (``main``, ``helper``, ``thread``)."""
    t, n = m["timings"], m["num_frames"]
    g = lambda k: t.get(k, 0.0) / n  # noqa: E731
    helper, main_plan = g("prefetched_s"), g("sample_s") + g("physics_s") - g("prefetched_s")
    call = g("renderer_render_s") - g("cycles_path_trace_s")
    return {
        "wall": (wall / n, ""),
        "path trace (Cycles)": (g("cycles_path_trace_s"), ""),
        "outside path trace": (wall / n - g("cycles_path_trace_s"), "main"),
        "sample + physics (main)": (main_plan, "main"),
        "sample + physics (helper)": (helper, "helper"),
        "waiting for the helper": (g("prefetch_wait_s"), "main"),
        "scene build (bpy)": (g("renderer_build_s"), "main"),
        "render call beyond path tracing": (call, "main"),
        "  of it Cycles sync": (g("cycles_sync_s"), "main"),
        "EXR read + extraction": (g("renderer_extract_s"), "thread" if on_thread else "main"),
        "px_count_all": (g("renderer_raster_s"), "thread" if on_thread else "main"),
        "waiting for the extraction": (g("renderer_extract_wait_s"), "main"),
        "cleanup (bpy)": (g("renderer_cleanup_s"), "main"),
        "annotate": (g("annotate_s"), "main"),
        "hand-off to the writer + waits": (g("write_s"), "main"),
        "writer thread (encode + write)": (g("writer_busy_s"), "thread"),
    }


def _table(rows: dict[str, dict], assume: float) -> None:
    modes = list(rows)
    print(f"\n{'s/frame':<34}" + "".join(f"{m:>10}" for m in modes) + "   where (new)")
    for key in rows[modes[0]]:
        print(f"  {key:<32}" + "".join(f"{rows[m][key][0]:10.3f}" for m in modes) + f"   {rows[modes[-1]][key][1]}")
    print()
    for m in modes:
        r = rows[m]
        outside = r["outside path trace"][0]
        off_main = sum(v for k, (v, where) in r.items() if where in ("helper", "thread"))
        waits = sum(r[k][0] for k in ("waiting for the helper", "waiting for the extraction"))
        main_work = max(outside - waits, 0.0)
        frac = off_main / (off_main + main_work) if off_main + main_work > 0 else 0.0
        print(f"{m}: outside path trace {outside:.3f} s/frame (the goal: <= 0.2); CPU work off the main thread "
              f"{off_main:.3f} s/frame = {100 * frac:.0f} % of the CPU work outside path tracing (overlapped)")
        print(f"  at {assume:g} s of path tracing per frame: <= {1 / max(assume, outside):.3f} frames/s "
              f"(1 / max(path trace, outside)), {1 / (assume + outside):.3f} frames/s with one worker per GPU")


if __name__ == "__main__":
    main()
