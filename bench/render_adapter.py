"""Benchmark the Blender adapter: seconds per frame and the share of wall time outside Cycles' path tracing.

    python -m bench.render_adapter --width 640 --height 480 --samples 16 --objects 5 --views 4

Renders ``--scenes`` hand-made scenes (``blender_scenes.demo``: primitives 5-15 cm, an HDRI, two lights, one
texture) after one untimed warm-up scene (Cycles loads its kernels on the first render of a process), and prints
per-frame wall time, the breakdown of ``BlenderRenderer.last_timings``, and peak RSS.
"""

from __future__ import annotations

import resource
import tempfile
import time

from bench import render_size_parser
from blender_scenes.demo import default_K, demo_spec


def main(argv: list[str] | None = None) -> None:
    ap = render_size_parser(__doc__, width=640, height=480, samples=16, objects=5, views=4)
    ap.add_argument("--scenes", type=int, default=2, help="timed scenes (after one warm-up scene)")
    ap.add_argument("--no-denoise", action="store_true")
    ap.add_argument("--filter-width", type=float, default=0.01, help="RGB pixel filter (px); >0.01: anti-aliased")
    ap.add_argument("--threads", type=int, default=0)
    ap.add_argument("--device", default="CPU")
    args = ap.parse_args(argv)

    t0 = time.perf_counter()
    from blender_scenes.renderer import BlenderRenderer  # bpy import + Blender start are part of the startup time

    renderer = BlenderRenderer(threads=args.threads)
    startup = time.perf_counter() - t0
    K = default_K(args.width, args.height)
    keys = ("build", "render", "cycles_sync", "cycles_path_trace", "extract", "raster", "extract_wait", "cleanup",
            "total")
    sums = dict.fromkeys(keys, 0.0)
    frames = 0
    with tempfile.TemporaryDirectory() as tmp:
        for s in range(args.scenes + 1):
            spec = demo_spec(f"{tmp}/scene{s}", n_objects=args.objects, n_views=args.views, width=args.width,
                             height=args.height, samples=args.samples, denoise=not args.no_denoise, K=K, seed=s,
                             scene_id=s, filter_width=args.filter_width, device=args.device)
            renderer.render(spec)
            t = renderer.last_timings
            label = "warm-up" if s == 0 else f"scene {s}"
            print(f"{label:>8}: " + "  ".join(f"{k} {t.get(k, 0.0):.3f}" for k in keys))
            if s == 0:
                continue
            for k in keys:
                sums[k] += t.get(k, 0.0)
            frames += args.views
    renderer.close()

    total = sums["total"]
    outside_render = sums["build"] + sums["extract_wait"] + sums["cleanup"]  # extract + raster: on a thread
    outside_trace = total - sums["cycles_path_trace"]
    peak_mib = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(f"\n{args.width}x{args.height}, {args.samples} samples, denoise={not args.no_denoise}, "
          f"{args.objects} objects, {args.views} views, {args.scenes} scenes, filter_width={args.filter_width}, "
          f"device={renderer.last_device}")
    print(f"startup (import bpy + factory scene): {startup:.2f} s")
    print(f"seconds per frame: {total / frames:.3f}")
    for k in keys[:-1]:
        print(f"  {k:<18} {sums[k] / frames:8.3f} s/frame  {100 * sums[k] / total:5.1f} %")
    print(f"outside the render calls (build + waiting for the extraction thread + cleanup): "
          f"{100 * outside_render / total:.1f} %")
    print(f"outside Cycles' path tracing (everything but cycles_path_trace): {100 * outside_trace / total:.1f} %")
    print(f"peak RSS: {peak_mib:.0f} MiB")


if __name__ == "__main__":
    main()
