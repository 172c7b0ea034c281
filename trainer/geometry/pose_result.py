"""What the pose solver returns per support view (``PoseResult``: pose, inlier statistics, the alignment loss) and
FS6D's choice among a query's k views (``select_best_view``, §3.3.5: the lowest alignment loss wins)."""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import Tensor

__all__ = ["PoseResult", "cloud_fitness_loss", "select_best_view", "select_by_fitness"]


@dataclass
class PoseResult:
    """Per-view pose from ``ransac_umeyama`` (``*`` = its batch shape, N = correspondences per view).

    Fields:
        R: (*, 3, 3) rotation of ``T_cam_obj``. t: (*, 3) translation, metres.
        num_inliers: (*,) int64, correspondences with residual < ``threshold`` under (R, t).
        num_valid: (*,) int64, real (unmasked) correspondences of the view.
        inlier_ratio: (*,) ``num_inliers / num_valid`` (0 where a view has none).
        residual: (*,) mean ``||dst - (R src + t)||`` over the inliers, metres (``inf`` where there are none).
        valid: (*,) bool, a non-degenerate hypothesis was found and ``num_inliers >= min_inliers``.
        inlier_mask: (*, N) bool.
        iterations: (*,) int64, hypotheses the view drew before its confidence bound (or the cap) stopped it.
        threshold: the inlier threshold used, metres.
    """

    R: Tensor
    t: Tensor
    num_inliers: Tensor
    num_valid: Tensor
    inlier_ratio: Tensor
    residual: Tensor
    valid: Tensor
    inlier_mask: Tensor
    iterations: Tensor
    threshold: float

    @property
    def T_cam_obj(self) -> Tensor:
        """(*, 4, 4) homogeneous pose."""
        T = torch.zeros(self.R.shape[:-2] + (4, 4), dtype=self.R.dtype, device=self.R.device)
        T[..., :3, :3] = self.R
        T[..., :3, 3] = self.t
        T[..., 3, 3] = 1.0
        return T

    def alignment_loss(self) -> Tensor:
        """(*,) the best-view criterion of ``select_best_view``: the mean *truncated* residual over all real
        correspondences, ``(1 / n_valid) sum_i min(r_i, threshold)``.

        Since inliers are exactly the correspondences with ``r_i < threshold``, this equals
        ``inlier_ratio * residual + (1 - inlier_ratio) * threshold``: the mean inlier residual, plus a penalty of
        one threshold per outlier (the MSAC cost of Torr & Zisserman 2000, normalised by the number of matches). A
        view with few inliers cannot win by fitting those few well. Views with no real correspondence get
        ``threshold`` (as if all were outliers).
        """
        ratio = self.inlier_ratio
        res = torch.where(self.num_inliers > 0, self.residual, torch.zeros_like(self.residual))
        return ratio * res + (1.0 - ratio) * self.threshold

    def select(self, index: Tensor) -> PoseResult:
        """Pick one view along the last batch dimension: ``index`` (*[:-1]) int64 -> a result of batch shape *[:-1]."""
        def take(x: Tensor) -> Tensor:
            extra = x.ndim - index.ndim - 1
            idx = index.reshape(index.shape + (1,) + (1,) * extra).expand(index.shape + (1,) + x.shape[index.ndim + 1:])
            return torch.gather(x, index.ndim, idx).squeeze(index.ndim)

        fields = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name != "threshold"}
        return PoseResult(**{k: take(v) for k, v in fields.items()}, threshold=self.threshold)

    def to(self, device: torch.device | str) -> PoseResult:
        names = [f.name for f in dataclasses.fields(self) if f.name != "threshold"]
        return dataclasses.replace(self, **{k: getattr(self, k).to(device) for k in names})


def select_best_view(results: PoseResult) -> tuple[Tensor, PoseResult]:
    """FS6D §3.3.5: of the k poses of a query (one per support view), keep the one with the minimum alignment loss.

    The loss is ``PoseResult.alignment_loss()``, the mean truncated residual over the view's correspondences
    (``inlier_ratio * mean_inlier_residual + (1 - inlier_ratio) * threshold``). Views whose result is not ``valid``
    (degenerate, or fewer than ``min_inliers`` inliers) rank after every valid view; among invalid views the loss
    still orders them (so a query whose views are all invalid still gets its least-bad pose, flagged invalid).
    Ties go to the lowest view index.

    Args:
        results: ``PoseResult`` of batch shape (*, K): the last batch dimension indexes the support views.

    Returns:
        ``(best (*,) int64 view index, PoseResult of batch shape (*,))``.
    """
    if results.R.ndim < 3:
        raise ValueError("select_best_view: results need a view dimension, batch shape (*, K)")
    loss = results.alignment_loss()  # (*, K), each in [0, threshold]
    penalty = 2.0 * results.threshold + 1.0
    loss = torch.where(results.valid, loss, loss + penalty)
    best = loss.argmin(dim=-1)  # first minimum on ties
    return best, results.select(best)


def cloud_fitness_loss(R: Tensor, t: Tensor, model: Tensor, model_valid: Tensor, scene: Tensor, scene_valid: Tensor,
                       threshold: float, *, method: str = "auto") -> Tensor:
    """How well poses put an object's points onto a scene cloud: the mean truncated distance from every valid
    ``model`` point, moved by the pose, to its nearest valid ``scene`` point (``(1 / n) sum_i min(d_i, threshold)``;
    the cloud-to-cloud check of Open3D's ``evaluate_registration``, whose fitness counts the points within the
    distance, as a truncated cost).

    Args:
        R: (*, K, 3, 3), t: (*, K, 3) K poses per item. model: (*, M, 3) object-frame points (e.g. every support
            view's), model_valid: (*, M) bool. scene: (*, Nq, 3) camera-frame points, scene_valid: (*, Nq) bool.
        method: ``"kdtree"`` (scipy's k-d tree on each item's scene cloud, all K poses' points in one query, float64;
            ~10x faster than the dense distances on the CPU at eval's 16 views x 256 points), ``"dense"`` (all
            pairwise distances in torch, on the tensors' device), ``"auto"``: the k-d tree for CPU tensors.

    Returns:
        (*, K) in [0, threshold]; ``threshold`` where the model or the scene has no valid point.
    """
    if method == "auto":
        method = "kdtree" if R.device.type == "cpu" else "dense"
    if method == "kdtree":
        return _fitness_kdtree(R, t, model, model_valid, scene, scene_valid, threshold)
    if method != "dense":
        raise ValueError(f"method must be 'auto', 'kdtree' or 'dense', got {method!r}")
    K = R.shape[-3]
    sv = scene_valid.bool()
    out = []
    for j in range(K):  # one pose at a time: (*, M, Nq) distances stay small
        moved = torch.einsum("...ij,...mj->...mi", R[..., j, :, :].to(model.dtype), model) + t[..., j, None, :]
        # direct differences, not cdist's |a|^2 + |b|^2 - 2ab (which loses millimetres at a metre in float32)
        d = torch.cdist(moved, scene.to(moved.dtype), compute_mode="donot_use_mm_for_euclid_dist")
        d = d.masked_fill(~sv[..., None, :], float("inf")).amin(-1)  # (*, M)
        d = d.clamp(max=threshold).masked_fill(~model_valid.bool(), 0.0)
        n = model_valid.sum(-1)
        out.append(torch.where(n > 0, d.sum(-1) / n.clamp(min=1), torch.full_like(d[..., 0], threshold)))
    return torch.stack(out, dim=-1)


def _fitness_kdtree(R: Tensor, t: Tensor, model: Tensor, model_valid: Tensor, scene: Tensor, scene_valid: Tensor,
                    threshold: float) -> Tensor:
    """``cloud_fitness_loss`` with a k-d tree per item (the same values, summed in another order)."""
    import numpy as np
    from scipy.spatial import cKDTree

    batch = R.shape[:-3]
    K = R.shape[-3]
    dt = torch.promote_types(R.dtype, model.dtype)
    Rn = R.detach().to("cpu", torch.float64).reshape(-1, K, 3, 3).numpy()
    tn = t.detach().to("cpu", torch.float64).reshape(-1, K, 3).numpy()
    mn = model.detach().to("cpu", torch.float64).expand(*batch, *model.shape[-2:]).reshape(-1, model.shape[-2], 3)
    mv = model_valid.detach().bool().cpu().expand(*batch, model_valid.shape[-1]).reshape(-1, model_valid.shape[-1])
    sn = scene.detach().to("cpu", torch.float64).expand(*batch, *scene.shape[-2:]).reshape(-1, scene.shape[-2], 3)
    svn = scene_valid.detach().bool().cpu().expand(*batch, scene_valid.shape[-1]).reshape(-1, scene_valid.shape[-1])
    mn, mv, sn, svn = mn.numpy(), mv.numpy(), sn.numpy(), svn.numpy()
    out = np.full((len(Rn), K), float(threshold))
    for i in range(len(Rn)):
        pts, cloud = mn[i][mv[i]], sn[i][svn[i]]
        if len(pts) == 0 or len(cloud) == 0:
            continue
        moved = np.einsum("kij,mj->kmi", Rn[i], pts) + tn[i][:, None, :]  # (K, M', 3)
        d, _ = cKDTree(cloud).query(moved.reshape(-1, 3), distance_upper_bound=threshold)
        out[i] = np.minimum(d, threshold).reshape(K, len(pts)).sum(-1) / len(pts)
    return torch.from_numpy(out).reshape(*batch, K).to(device=R.device, dtype=dt)


def select_by_fitness(results: PoseResult, model: Tensor, model_valid: Tensor, scene: Tensor, scene_valid: Tensor,
                      threshold: float) -> tuple[Tensor, PoseResult]:
    """Like ``select_best_view``, but the K views' poses are ranked by ``cloud_fitness_loss`` of the whole object
    (every support view's points) on the query cloud instead of by their own correspondences' loss: a geometric
    check of each pose against all the points, the same for every view (not FS6D's rule; ``eval --select fitness``).
    Views whose result is not ``valid`` rank after every valid one; ties go to the lowest view index.

    Args:
        results: batch shape (*, K). model / model_valid: (*, M, 3) / (*, M). scene / scene_valid: (*, Nq, 3) /
            (*, Nq). threshold: the truncation distance, metres.
    """
    loss = cloud_fitness_loss(results.R, results.t, model, model_valid, scene, scene_valid, threshold).to(
        results.R.dtype)
    loss = torch.where(results.valid, loss, loss + 2.0 * threshold + 1.0)
    best = loss.argmin(dim=-1)
    return best, results.select(best)
