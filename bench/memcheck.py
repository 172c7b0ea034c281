"""Memory over many scenes in one process: does the renderer's cleanup keep RSS flat?

    python -m bench.memcheck --scenes 50

Renders ``--scenes`` tiny scenes (``blender_scenes.demo``; every scene writes its own new meshes, texture and HDRI
files, so nothing can be shared between scenes) and prints the resident set size at the start, after the first
scene (Cycles' kernels and buffers are loaded by then), every 10 scenes and at the end, plus the data blocks left
in ``bpy.data`` and the size of the renderer's numpy mesh cache (bounded; it holds every distinct mesh until its
byte budget is reached, and here every scene has new meshes, so it grows by design).
"""

from __future__ import annotations

import resource
import tempfile
import time

from bench import render_size_parser


def rss_mib() -> float:
    """Current resident set size (``VmRSS`` from /proc/self/status) in MiB."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def main(argv: list[str] | None = None) -> None:
    ap = render_size_parser(__doc__, width=64, height=48, samples=4, objects=5, views=2)
    ap.add_argument("--scenes", type=int, default=50)
    args = ap.parse_args(argv)

    import bpy

    from blender_scenes.demo import demo_spec
    from blender_scenes.renderer import BlenderRenderer

    def blocks() -> str:
        ids = " ".join(f"{k}={len(getattr(bpy.data, k))}" for k in ("objects", "meshes", "materials", "images",
                                                                      "lights", "worlds", "node_groups"))
        return f"{ids}; mesh cache {renderer._mesh_cache_bytes / 2**20:.1f} MiB"

    renderer = BlenderRenderer()
    print(f"start            RSS {rss_mib():7.1f} MiB  ({blocks()})", flush=True)
    t0 = time.perf_counter()
    first = first_cache = 0.0
    with tempfile.TemporaryDirectory() as tmp:
        for s in range(1, args.scenes + 1):
            spec = demo_spec(f"{tmp}/scene{s}", n_objects=args.objects, n_views=args.views, width=args.width,
                             height=args.height, samples=args.samples, seed=s, scene_id=s)
            renderer.render(spec)
            if s == 1:
                first = rss_mib()
                first_cache = renderer._mesh_cache_bytes / 2**20
                print(f"after scene {s:3d}  RSS {first:7.1f} MiB  ({blocks()})", flush=True)
            if s % 10 == 0:
                print(f"after scene {s:3d}  RSS {rss_mib():7.1f} MiB  ({blocks()})  {time.perf_counter() - t0:6.1f} s",
                      flush=True)
    end = rss_mib()
    cache_mib = renderer._mesh_cache_bytes / 2**20
    renderer.close()
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    print(f"end              RSS {end:7.1f} MiB  (growth since scene 1: {end - first:+.1f} MiB over "
          f"{args.scenes - 1} scenes, of which the mesh cache holds {cache_mib - first_cache:.1f} MiB)  "
          f"peak {peak:.1f} MiB")


if __name__ == "__main__":
    main()
