"""Collision shapes: V-HACD in a child process with a deadline, the convex hull, an inflated box for flat meshes."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import numpy as np

from generator.assets.prepare.params import (
    PrepareParams,
)
from generator.core.meshio import load_obj, write_obj
from generator.run.deadlines import child_env


# ---------------------------------------------------------------------------------------------------- collision
def _write_hull(V: np.ndarray, out: Path) -> str:
    import trimesh

    try:
        hull = trimesh.convex.convex_hull(V)
        if len(hull.faces) >= 4 and hull.volume > 0:
            write_obj(out, hull.vertices, hull.faces, object_name="hull_0", header="convex hull (metres)")
            return "hull"
    except Exception:
        pass
    # Flat or degenerate: a box around the bounds, at least 1 mm thick so physics has a volume.
    lo, hi = V.min(axis=0), V.max(axis=0)
    box = trimesh.creation.box(extents=np.maximum(hi - lo, 1e-3))
    box.apply_translation((lo + hi) / 2)
    write_obj(out, box.vertices, box.faces, object_name="box_0", header="bounding box (metres)")
    return "bbox"


def make_collision(mesh_path: str | os.PathLike, out_path: str | os.PathLike, params: PrepareParams) -> str:
    """Write a collision shape for the canonical mesh at ``mesh_path`` to ``out_path`` (OBJ, one ``o`` per convex
    part, metres). Returns the method actually used: ``"vhacd"``, ``"hull"`` or ``"bbox"``."""
    out = Path(out_path)
    V, _, _ = load_obj(mesh_path)
    if params.collision not in ("vhacd", "hull"):
        raise ValueError(f"collision must be 'vhacd' or 'hull', got {params.collision!r}")
    if params.collision == "vhacd":
        tmp = out.with_name(f".{out.name}.vhacd{os.getpid()}.obj")
        log = out.with_name(f".{out.name}.vhacd{os.getpid()}.log")
        try:
            # V-HACD is native code that can take arbitrarily long (or hang): it runs in its own process with a
            # deadline (killed past it), which also keeps pybullet's C-level printing out of our output.
            cmd = [sys.executable, "-m", "generator.assets.prepare._vhacd", str(mesh_path), str(tmp), str(log),
                   str(int(params.vhacd_resolution)), repr(float(params.vhacd_concavity)),
                   str(int(params.vhacd_max_vertices_per_hull))]
            timeout = params.vhacd_timeout_s if params.vhacd_timeout_s > 0 else None
            subprocess.run(cmd, stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                           timeout=timeout, check=True, env=child_env())
            if tmp.is_file():
                Vc, Fc, _ = load_obj(tmp)
                if len(Vc) >= 4 and len(Fc) >= 4:
                    os.replace(tmp, out)
                    return "vhacd"
        except (subprocess.TimeoutExpired, subprocess.CalledProcessError, OSError, ValueError):
            pass  # V-HACD is best effort: the hull below is always a valid (coarser) shape
        finally:
            for p in (tmp, log):
                p.unlink(missing_ok=True)
    return _write_hull(V, out)
