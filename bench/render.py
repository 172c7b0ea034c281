"""``make bench-render``: the whole render pipeline at a stated reference setting, where the time goes.

    python -m bench.render [--width 640 --height 480 --samples 16 --objects 5 --views 4 --scenes 2] [--device gpu]

Renders one real shard (embedded assets, PyBullet settling, Blender/Cycles, annotation, EXR writing) into a
temporary folder, after a warm-up scene, and prints seconds per frame, each stage's share of the wall time, the
share spent outside Cycles' own path tracing (scene build and sync, physics, pass extraction, annotation, writing:
the overhead this project adds), and peak memory, on the device that rendered (``--device``: ``render.device``, CPU
by default; ``gpu`` = OptiX, then CUDA, HIP, Metal, oneAPI, falling back to the CPU with a printed line; the device
is named as the shard manifest's ``software`` records it). Target: overhead under 10 % of wall time per frame.

The same shard is rendered twice, side by side in one run (two fresh datasets, identical scenes and bytes): frames
written on the shard writer's thread while the next scene is built (``render_shard``'s default) and written in the
foreground before the next scene starts (``--writer foreground`` or ``background`` runs one of them only).
"""

from __future__ import annotations

import resource
import tempfile
import time
from pathlib import Path

from bench import render_size_parser


def main(argv: list[str] | None = None) -> None:
    ap = render_size_parser(__doc__, width=640, height=480, samples=16, objects=5, views=4)
    ap.add_argument("--scenes", type=int, default=2)
    ap.add_argument("--cache", default="data/cache", help="asset cache (prepared meshes are reused)")
    ap.add_argument("--device", default="CPU", help="render.device: CPU, GPU (the first backend found), OPTIX, CUDA...")
    ap.add_argument("--writer", choices=("both", "background", "foreground"), default="both",
                    help="how frames are written: on the writer's thread, in the foreground, or both side by side")
    args = ap.parse_args(argv)

    from generator.cli import make_renderer
    from generator.config import load_config
    from generator.formats.shards import open_dataset
    from generator.run.dataset import open_or_create_dataset
    from generator.run.shard import render_shard

    fx = 572.4 * args.width / 640
    cfg = load_config("default", [
        f"camera.width={args.width}", f"camera.height={args.height}", f"camera.fx={fx}", f"camera.fy={fx}",
        f"render.samples={args.samples}", f"scene.objects_per_scene=[{args.objects}, {args.objects}]",
        f"scene.views_per_scene={args.views}", f"scene.scenes_per_shard={args.scenes}",
        f'assets.cache="{args.cache}"', "assets.max_objects=40", f'render.device="{args.device}"',
    ])
    modes = ("foreground", "background") if args.writer == "both" else (args.writer,)
    runs = {}
    with tempfile.TemporaryDirectory() as tmp:
        renderer = make_renderer(cfg)
        for i, mode in enumerate(modes):
            root = Path(tmp) / f"ds-{mode}"
            ctx = open_or_create_dataset(root, cfg, progress=True)
            if i == 0:  # warm-up: Cycles loads its kernels on the first render of a process
                render_shard(ctx, 1, renderer)
            t0 = time.perf_counter()
            render_shard(ctx, 0, renderer, background_writes=mode == "background")
            runs[mode] = (time.perf_counter() - t0, open_dataset(root).shard(0).manifest)
        renderer.close()
    for mode, (wall, m) in runs.items():
        _report(args, mode, wall, m)
    if len(runs) == 2:
        (wf, _), (wb, _) = runs["foreground"], runs["background"]
        print(f"\nbackground writer vs foreground: {wb / wf:.3f}x the wall time ({wf - wb:.1f} s "
              f"saved per shard, {100 * (wf - wb) / wf:.1f} %)")
    print(f"peak RSS: {resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MiB")


def _report(args, mode: str, wall: float, m: dict) -> None:
    t = m["timings"]
    frames = m["num_frames"]
    sw = m.get("software", {})
    device = f"{sw.get('cycles_device', '?')} ({sw.get('cycles_device_names', '?')})"
    trace = t.get("cycles_path_trace_s", 0.0)
    print(f"\n[{mode} writer] reference: {args.width}x{args.height}, {args.samples} samples, denoised, "
          f"{args.objects} objects, {args.views} views x {args.scenes} scenes = {frames} frames, "
          f"requested device {args.device}")
    print(f"rendered on: {device}")
    print(f"seconds per frame (wall): {wall / frames:.2f}")
    for k in ("sample_s", "physics_s", "render_s", "renderer_build_s", "renderer_render_s", "cycles_sync_s",
              "cycles_path_trace_s", "renderer_extract_s", "renderer_raster_s", "renderer_cleanup_s", "annotate_s",
              "write_s"):
        if k in t:  # renderer_render is Cycles' render call per view: sync + path tracing + what Blender adds
            print(f"  {k[:-2]:<20} {t[k] / frames:8.3f} s/frame  {100 * t[k] / wall:5.1f} %")
    print(f"outside Cycles' path tracing (build, sync, physics, extraction, annotation, writing): "
          f"{100 * (wall - trace) / wall:.1f} % of wall time")


if __name__ == "__main__":
    main()
