"""The backbone's neighbourhoods of one view, in numpy / scipy: computed by the data loader, not on every forward.

``trainer.model.backbone.FFB6DBackbone`` needs, per view, index arrays that depend only on the view's points and the
network's shape, never on its weights: RandLA-Net's k nearest neighbours at every point stage, the down-sampling
neighbourhoods (each kept point's neighbours in the previous stage), the up-sampling nearest points, and, for the
point -> pixel fusion, each CNN cell's nearest valid points in image space. ``view_neighbours`` computes all of them
with ``scipy.spatial.cKDTree`` (O(N log N) per view instead of the backbone's O(N^2) ``cdist``), in the loader's
workers; the episode carries them (``trainer.data.batch.Episode.neighbours``) and the backbone uses them when given,
else computes them itself (``FFB6DBackbone.neighbours``, the same rules in torch).

The rules (those of the torch code, ``trainer.model.backbone``):

* Point stage s holds ``ceil(N / ratio ** s)`` points: stage 0 all N in their order, stage s >= 1 the first N_s of
  the valid-first order (a stable argsort of ``~valid``).
* Padding points (``valid`` False) are never anyone's neighbour, unless a stage has fewer valid points than k: then
  the missing neighbours are padding points (masked out by the backbone, which reads ``valid`` at the indices).
* Distances: Euclidean in 3D for the point stages. The backbone's geometry is the view's points rotated, centred and
  divided by one scale (``trainer.model.net.frame_agnostic_geometry``): the same neighbours, so the loader may use
  the points as they come (camera or object frame).
* Cells: the centre of cell (i, j) of an (H, W) map of an S x S crop is ``((i + 0.5) S / H, (j + 0.5) S / W)`` crop
  pixels, a point's position its pixel's centre ``(r + 0.5, c + 0.5)`` (``cell_point_neighbours``).

Neighbours at equal distance (ties) may come in another order, or another one of them may be kept at the k-th
place, than with the torch code; the distances are the same.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["NeighbourSpec", "cell_point_neighbours", "cnn_map_sizes", "knn", "point_stage_sizes",
           "valid_first_order", "view_neighbours"]


@dataclass(frozen=True)
class NeighbourSpec:
    """What the neighbourhoods depend on: the backbone's stages, sub-sampling ratio, k and fusion k."""

    num_stages: int
    point_ratio: int
    k: int
    fusion_k: int

    @staticmethod
    def from_model_config(m) -> NeighbourSpec:
        """From a ``trainer.config.ModelConfig`` (the backbone's arguments, ``trainer.model.net.FS6DModel``)."""
        return NeighbourSpec(len(m.cnn_widths), int(m.point_ratio), int(m.knn), int(m.fusion_knn))


def point_stage_sizes(N: int, num_stages: int, ratio: int) -> list[int]:
    """Points per stage: ``ceil(N / ratio ** s)`` (at least 1)."""
    return [max(1, math.ceil(N / ratio**s)) for s in range(num_stages)]


def cnn_map_sizes(S: int, num_stages: int) -> list[int]:
    """Side of the CNN's feature map at every stage for an S x S crop: the stride-2 stem (3x3, padding 1), then
    stage 0 at stride 1 and every later stage at stride 2 (``trainer.model.backbone``)."""
    h = (int(S) - 1) // 2 + 1
    out = [h]
    for _ in range(1, num_stages):
        h = (h - 1) // 2 + 1
        out.append(h)
    return out


def valid_first_order(valid: np.ndarray) -> np.ndarray:
    """(N,) int64: valid points first, each group in its order (the torch code's stable argsort of ``~valid``)."""
    return np.argsort(~np.asarray(valid, dtype=bool), kind="stable").astype(np.int64)


def knn(query: np.ndarray, ref: np.ndarray, k: int, ref_valid: np.ndarray) -> np.ndarray:
    """(M, min(k, N)) int64: the k nearest valid ``ref`` points of every ``query`` point, nearest first; where fewer
    than k refs are valid, the remaining columns hold padding (invalid) refs."""
    N = len(ref)
    k = min(int(k), N)
    ok = np.flatnonzero(ref_valid)
    out = np.empty((len(query), k), dtype=np.int64)
    kv = min(k, len(ok))
    if kv > 0:
        _, j = cKDTree(ref[ok]).query(query, k=kv)
        out[:, :kv] = ok[np.asarray(j).reshape(len(query), kv)]
    if kv < k:  # too few valid refs: padding refs fill the rest (masked out downstream)
        out[:, kv:] = np.flatnonzero(~np.asarray(ref_valid, dtype=bool))[: k - kv]
    return out


def cell_point_neighbours(pix: np.ndarray, valid: np.ndarray, S: int, H: int, W: int, k: int) -> np.ndarray:
    """(H*W, min(k, M)) int64: the k nearest valid points (image space, crop pixels) of every cell of an (H, W) map
    of an S x S crop; ``pix`` (M,) flat crop indices ``r * S + c``. The one place that says what "nearest" means for
    the point -> pixel fusion (the torch twin: ``trainer.model.backbone.cell_point_neighbours``)."""
    r, c = np.divmod(np.asarray(pix, dtype=np.int64), S)
    pts = np.stack([r, c], axis=-1) + 0.5
    ii = (np.arange(H) + 0.5) * (S / H)
    jj = (np.arange(W) + 0.5) * (S / W)
    cells = np.stack(np.meshgrid(ii, jj, indexing="ij"), axis=-1).reshape(H * W, 2)
    return knn(cells, pts, k, valid)


def view_neighbours(xyz: np.ndarray, pix: np.ndarray, valid: np.ndarray, S: int,
                    spec: NeighbourSpec) -> dict[str, np.ndarray]:
    """Every index array the backbone's forward needs for one view.

    Args:
        xyz: (N, 3) points (any frame, any one scale). pix: (N,) flat crop indices. valid: (N,) bool. S: crop side.

    Returns:
        ``nbr{s}`` (N_s, k'): RandLA neighbours in stage s; for s >= 1 ``down{s}`` (N_s, k') each stage-s point's
        neighbours in stage s-1 and ``up{s}`` (N_{s-1},) each stage-(s-1) point's nearest point of stage s;
        ``cell{s}`` (H_s * W_s, fusion k') each CNN cell's nearest points of stage s. int32 (the backbone widens).
    """
    xyz = np.asarray(xyz, dtype=np.float64)
    valid = np.asarray(valid, dtype=bool)
    pix = np.asarray(pix, dtype=np.int64)
    order = valid_first_order(valid)
    sizes = point_stage_sizes(len(xyz), spec.num_stages, spec.point_ratio)
    maps = cnn_map_sizes(S, spec.num_stages)
    P_xyz, P_pix, P_ok = [xyz], [pix], [valid]
    for s in range(1, spec.num_stages):
        idx = order[: sizes[s]]
        P_xyz.append(xyz[idx])
        P_pix.append(pix[idx])
        P_ok.append(valid[idx])
    out: dict[str, np.ndarray] = {}
    for s in range(spec.num_stages):
        out[f"nbr{s}"] = knn(P_xyz[s], P_xyz[s], spec.k, P_ok[s])
        if s > 0:
            out[f"down{s}"] = knn(P_xyz[s], P_xyz[s - 1], spec.k, P_ok[s - 1])
            out[f"up{s}"] = knn(P_xyz[s - 1], P_xyz[s], 1, P_ok[s])[:, 0]
        out[f"cell{s}"] = cell_point_neighbours(P_pix[s], P_ok[s], S, maps[s], maps[s], spec.fusion_k)
    return {k: v.astype(np.int32) for k, v in out.items()}
