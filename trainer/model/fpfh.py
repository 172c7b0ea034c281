"""Fast point feature histograms (FPFH, Rusu et al., ICRA 2009) of the backbone's own neighbourhoods, in torch.

An optional per-point input of the point network (``model.point_descriptors="fpfh"``): 33 numbers per point that do
not change when the view is rotated or moved, describing the surface around the point. The learned features of a
small network trained on few objects are not rotation invariant and see few shapes; FPFH is the classic descriptor
the registration baseline (``trainer.eval.baselines``, Open3D) matches with, so the network starts from what that
baseline knows and learns what to add to it.

For a point i with normal n_i and a neighbour j (the stage-0 RandLA neighbours, ``knn``), d = p_j - p_i, with the
Darboux frame ``u = n_i``, ``v = u x d / |d|``, ``w = u x v``: ``alpha = v . n_j``, ``phi = u . d / |d|``,
``theta = atan2(w . n_j, u . n_j)`` (Rusu et al. eq. 1-2). The simplified histogram SPFH(i) bins each of the three
over the neighbours into ``FPFH_BINS`` bins (linear interpolation between bin centres, so a feature moves smoothly
with the points); ``FPFH(i) = SPFH(i) + mean_j SPFH(j) * r / |d_ij|`` (eq. 3, with the neighbour weights made
scale-free by the mean neighbour distance r), and each of the three blocks is normalised to sum 1. Points without a
normal (zero) or without valid neighbours get zeros. Unlike PCL, the source of each pair is always the point itself
(no swap to the smaller angle): the features stay a function of the oriented surface, which is what the camera-facing
normals of ``trainer.geometry.normals`` give.
"""

from __future__ import annotations

import math

import torch

from trainer.model.backbone import gather_rows

__all__ = ["FPFH_BINS", "FPFH_DIM", "fpfh"]

FPFH_BINS = 11  # per angle, as PCL / Open3D
FPFH_DIM = 3 * FPFH_BINS


def _soft_hist(x: torch.Tensor, lo: float, hi: float, w: torch.Tensor) -> torch.Tensor:
    """x (V, N, K) values in [lo, hi], w (V, N, K) weights -> (V, N, FPFH_BINS) linearly interpolated histogram."""
    t = ((x - lo) / (hi - lo)).clamp(0.0, 1.0) * FPFH_BINS - 0.5  # bin-centre coordinates
    b0 = t.floor().clamp(-1, FPFH_BINS - 1)
    f = (t - b0).clamp(0.0, 1.0)
    out = torch.zeros(*x.shape[:2], FPFH_BINS + 2, dtype=x.dtype, device=x.device)  # one bin of margin each side
    out.scatter_add_(2, (b0 + 1).long(), w * (1 - f))
    out.scatter_add_(2, (b0 + 2).long(), w * f)
    h = out[..., 1:-1]
    h[..., 0] += out[..., 0]  # mass below the first centre stays in the first bin
    h[..., -1] += out[..., -1]
    return h


@torch.no_grad()
def fpfh(xyz: torch.Tensor, normals: torch.Tensor, nbr: torch.Tensor, ok: torch.Tensor) -> torch.Tensor:
    """FPFH of every point (module docstring).

    Args:
        xyz: (V, N, 3) points, normals: (V, N, 3) unit normals (0 = none), both in one frame. nbr: (V, N, K) each
            point's neighbour indices, ok: (V, N, K) bool (valid neighbours).

    Returns:
        (V, N, FPFH_DIM) float32.
    """
    xyz, normals = xyz.float(), normals.float()
    has_n = normals.norm(dim=-1) > 0.5  # (V, N)
    p_j, n_j = gather_rows(xyz, nbr), gather_rows(normals, nbr)  # (V, N, K, 3)
    d = p_j - xyz[:, :, None]
    dist = d.norm(dim=-1)  # (V, N, K)
    ok = ok & (dist > 1e-9) & has_n[:, :, None] & gather_rows(has_n[..., None].float(), nbr)[..., 0].bool()
    dn = d / dist.clamp(min=1e-9)[..., None]
    u = normals[:, :, None].expand_as(d)
    v = torch.cross(u, dn, dim=-1)
    v = v / v.norm(dim=-1, keepdim=True).clamp(min=1e-9)
    w = torch.cross(u, v, dim=-1)
    alpha = (v * n_j).sum(-1)
    phi = (u * dn).sum(-1)
    theta = torch.atan2((w * n_j).sum(-1), (u * n_j).sum(-1))
    wt = ok.float()
    spfh = torch.cat([_soft_hist(alpha, -1.0, 1.0, wt), _soft_hist(phi, -1.0, 1.0, wt),
                      _soft_hist(theta, -math.pi, math.pi, wt)], dim=-1)  # (V, N, 33)
    r = (dist * wt).sum(-1) / wt.sum(-1).clamp(min=1.0)  # (V, N) mean neighbour distance
    nw = wt * r[:, :, None] / dist.clamp(min=1e-9)  # (V, N, K) scale-free 1 / distance weights
    out = spfh + (gather_rows(spfh, nbr) * nw[..., None]).sum(2) / wt.sum(-1).clamp(min=1.0)[..., None]
    blocks = out.view(*out.shape[:2], 3, FPFH_BINS)
    blocks = blocks / blocks.sum(-1, keepdim=True).clamp(min=1e-9)
    return blocks.reshape(out.shape) * (wt.sum(-1) > 0)[..., None]
