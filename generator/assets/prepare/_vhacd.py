"""``python -m generator.assets.prepare._vhacd MESH OUT LOG RESOLUTION CONCAVITY MAX_VERTICES``: one V-HACD run.

Run as a child process by ``prepare.collision.make_collision`` with a deadline: V-HACD is native code that may take very
long or never return, and a process is the only thing that can be stopped from outside. Exit 0 when it wrote OUT.
"""

from __future__ import annotations

import sys
from pathlib import Path


def main(argv: list[str]) -> int:
    mesh, out, log, resolution, concavity, max_vertices = argv
    from generator.quiet import quiet_c_output

    with quiet_c_output():  # pybullet prints its build time and V-HACD its progress from C
        import pybullet as pb

        cid = pb.connect(pb.DIRECT)
        try:
            pb.vhacd(mesh, out, log, resolution=int(resolution), concavity=float(concavity),
                     maxNumVerticesPerCH=int(max_vertices), physicsClientId=cid)
        finally:
            pb.disconnect(cid)
    return 0 if Path(out).is_file() else 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
