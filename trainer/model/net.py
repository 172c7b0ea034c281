"""FS6D-DPM: few-shot 6D pose by dense RGB-D prototype matching (He et al., CVPR 2022), the network.

::

    support views (B, k)  ─┐                                                       ┌─ log-assignment (B, k, M+1, M+1)
                           ├─ FFB6D backbone ─ (B, 1+k, N, C) ─ first M points ─ transformer ─ Sinkhorn (per pair)
    query (B)             ─┘   (Siamese, one pass over all 1+k views)    self / cross / self (per pair)

``forward_features`` (timm's split) runs the backbone (``trainer.model.backbone``) on the query and the k support views
of
every episode in one batch of ``B * (1 + k)`` views -- one set of weights (Siamese, FS6D §3.3). ``forward_head``
turns the per-point features into dense prototypes and matches (§3.3, §3.3.4):

* **Layout**: each (query, support view) pair is its own matching problem, batched as ``B * k`` pairs: the query's
  backbone features are shared (computed once) and copied per view, then the transformer (self / cross / self,
  ``trainer.model.attention``) conditions both sides on the pair, and a ``(M+1) x (M+1)`` Sinkhorn assignment with a
  dustbin is solved per pair (``trainer.model.matching``). This is the layout of the ground truth (``match_s2q`` /
  ``match_q2s`` are per view), keeps each assignment a proper partial permutation (a query point may match one
  point of *each* view: the views overlap), and keeps memory linear in k.
* **Scores** ``C(i, j) = <P_i, Q_j> / sqrt(d)`` after a final linear projection (SuperGlue eq. 7, ``final_proj``).
* ``match_points`` M: attention and matching use the first M points of every view (a uniform random subset: the
  episode's points are a random sample; padding comes last), so that the N x N assignment stays affordable for large
  N (the paper preset's 12800 points); the backbone always sees all N. With M < N the ground truth is recomputed on
  the subsets by the same rule (``trainer.model.matching.mutual_nearest_matches_torch``).

**Frame-agnostic geometry** (the point net must not read the pose off its input frames): support points arrive in
the object frame and query points in the camera frame. Both are given to the point net in *their own camera's*
orientation -- support points are rotated by their view's known ``R_cam_obj`` (``support_T_cam_obj``; the support
poses are part of the few-shot input) -- then centred on the mean of the view's valid points (translation removed)
and divided by the object diameter (``geom_scale="diameter"``; the scale of the object is known from its support
views), so every cloud is "a view of an object of unit size, centred" and the support side carries no canonical
orientation that the query side lacks. Normals are rotated likewise (unit length, no centring). RGB at each point's
pixel (ImageNet-normalised) is the third input group.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import torch
from torch import nn

from trainer.config import ModelConfig, TrainerConfig
from trainer.geometry.correspondence import assignment_nll
from trainer.model.attention import DensePrototypeTransformer
from trainer.model.backbone import FFB6DBackbone, knn
from trainer.model.fpfh import FPFH_BINS, FPFH_DIM, fpfh
from trainer.model.matching import (
    MatchCounts,
    log_optimal_transport,
    match_counts,
    mutual_nearest_matches_torch,
    predict_matches,
    view_consensus,
)

__all__ = [
    "FS6DModel",
    "MatchOutput",
    "SupportCache",
    "batch_match_counts",
    "build_model",
    "count_parameters",
    "frame_agnostic_geometry",
    "ground_truth_matches",
    "matching_loss",
    "query_points_object_frame",
]


@dataclass
class SupportCache:
    """What depends only on an object's k support views (``FS6DModel.encode_supports``), computed once per object:
    feat (k, N, C) their backbone features after the fusion, valid (k, N), side (k, M, C) the first M points after
    the transformer's leading self layers (``DensePrototypeTransformer.encode_side``); oneway (``model.head=
    "oneway"`` only) the whole support side of that head: the views' features entering each cross layer, each
    (k, M, C), and their final descriptors (k, M, C) (``DensePrototypeTransformer.support_path``)."""

    feat: torch.Tensor
    valid: torch.Tensor
    side: torch.Tensor
    oneway: tuple[list[torch.Tensor], torch.Tensor] | None = None


@dataclass
class MatchOutput:
    """What the network returns for B episodes with k support views, M matched points of N per view, C = feat_dim.

    log_assign: (B, k, M+1, M+1) float32 log-assignment per (query, support view) pair, dustbin last.
    support_desc: (B, k, M, C) and query_desc: (B, k, M, C) the final descriptors (the query's per pair).
    support_valid: (B, k, M) bool, query_valid: (B, M) bool (the masks used). num_points: N.
    threshold: the model's ``match_threshold`` (``ModelConfig``), the probability rule of ``predict`` -- the model
    owns it, as SuperGlue's config does; callers never pass it around. top_k: the model's ``match_top_k`` (0 = every
    match that passes the threshold; else the k most probable per pair).
    probability: the model's ``match_probability``: ``"pair"`` = a mutual match's probability is its pair's own
    assignment entry (SuperGlue); ``"consensus"`` = the k views' consensus on it (``view_consensus``: the mass that
    all k views of the episode put within ``radius`` of its support point, in the object frame they share), for
    which ``forward`` keeps the episode's ``support_points`` (B, k, M, 3) and correspondence ``radius`` (B,).
    """

    log_assign: torch.Tensor
    support_desc: torch.Tensor
    query_desc: torch.Tensor
    support_valid: torch.Tensor
    query_valid: torch.Tensor
    num_points: int
    threshold: float = 0.0
    top_k: int = 0
    probability: str = "pair"
    support_points: torch.Tensor | None = None
    radius: torch.Tensor | None = None

    @property
    def match_points(self) -> int:
        return int(self.log_assign.shape[-2] - 1)

    def query_prob(self) -> torch.Tensor | None:
        """(B, k, M) the probability each query point's best support point of each view has under the model's
        ``probability`` rule (``predict_matches``'s ``query_prob``); None for ``"pair"`` (the entries themselves)."""
        if self.probability == "pair":
            return None
        if self.probability != "consensus" or self.support_points is None or self.radius is None:
            raise ValueError(f"MatchOutput: probability {self.probability!r} needs 'pair', or 'consensus' with the "
                             "support points and radius")
        return view_consensus(self.log_assign, self.support_points, self.radius, self.support_valid)[1]

    def predict(self, threshold: float | None = None) -> torch.Tensor:
        """(B, k, N) int64 ``match_s2q``-style predictions in the episode's point indices (-1 = none); points
        beyond the first M are never matched. See ``trainer.model.matching.predict_matches``. ``threshold``:
        default the model's ``match_threshold`` (``self.threshold``); pass one only to measure another rule."""
        threshold = self.threshold if threshold is None else threshold
        s2q = predict_matches(self.log_assign, threshold, self.support_valid,
                              self.query_valid[:, None].expand_as(self.support_valid), self.top_k,
                              self.query_prob())
        pad = self.num_points - s2q.shape[-1]
        return torch.nn.functional.pad(s2q, (0, pad), value=-1) if pad else s2q


def frame_agnostic_geometry(points: torch.Tensor, valid: torch.Tensor, scale: torch.Tensor | None,
                            R: torch.Tensor | None = None) -> torch.Tensor:
    """Rotate (optional), centre on the mean of the valid points, divide by ``scale``.

    Args:
        points: (*, N, 3). valid: (*, N) bool. scale: (*,) or None (1). R: (*, 3, 3) applied first (``R @ p``).

    Returns:
        (*, N, 3).
    """
    if R is not None:
        points = torch.einsum("...ij,...nj->...ni", R, points)
    w = valid.to(points.dtype)[..., None]  # (*, N, 1)
    mean = (points * w).sum(-2, keepdim=True) / w.sum(-2, keepdim=True).clamp(min=1.0)  # (*, 1, 3)
    out = points - mean
    if scale is not None:
        out = out / scale.clamp(min=1e-6)[..., None, None]
    return out


def query_points_object_frame(batch) -> torch.Tensor:
    """(B, N, 3): the query points mapped into the object frame by the ground truth, ``inv(T_cam_obj) @ p``."""
    T = batch.T_cam_obj
    R, t = T[:, :3, :3], T[:, :3, 3]
    return torch.einsum("bji,bnj->bni", R, batch.query_points - t[:, None])  # R^T (p - t)


class FS6DModel(nn.Module):
    """The FS6D-DPM network (see the module docstring). ``forward(batch) -> MatchOutput``.

    ``batch`` is a ``trainer.data.batch.Episode`` (collated), of which it reads: ``query_rgb``, ``query_points``,
    ``query_normals``, ``query_pix``, ``query_valid``, ``support_rgb``, ``support_points``, ``support_normals``,
    ``support_pix``, ``support_valid``, ``support_T_cam_obj`` and ``diameter_m`` -- all available at inference
    (no query pose, no query mask).
    """

    def __init__(self, cfg: ModelConfig) -> None:
        super().__init__()
        self.cfg = cfg
        n_fpfh = len(cfg.fpfh_knn) * (cfg.point_descriptors == "fpfh")
        in_pf = 3 + 3 * cfg.use_normals + 3 * cfg.use_rgb_points + FPFH_DIM * n_fpfh
        self.backbone = FFB6DBackbone(cfg.cnn_widths, cfg.cnn_depths, cfg.point_widths, cfg.point_ratio, cfg.knn,
                                      cfg.fusion_knn, in_pf, cfg.fusion)
        d = cfg.feat_dim
        # FFB6D's dense fusion of the two branches' per-point features into one descriptor.
        # LayerNorm last: unit-scale descriptors into the transformer whatever the backbone's depth.
        self.fuse = nn.Sequential(nn.Linear(self.backbone.out_dim, d), nn.LayerNorm(d), nn.ReLU(inplace=True),
                                  nn.Linear(d, d), nn.LayerNorm(d))
        self.transformer = DensePrototypeTransformer(d, cfg.num_heads, cfg.attention_layers)
        self.final_proj = nn.Linear(d, d)  # SuperGlue's final projection before the scores
        # Small initial scores: matching starts near-uniform instead of confidently wrong (similar-looking points have
        # near-parallel descriptors, and <P, Q> / sqrt(d) of two such grows like sqrt(d): an initial NLL of ~10 for the
        # paper preset with the default init, ~1 with this one).
        nn.init.normal_(self.final_proj.weight, std=0.2 * d**-0.5)
        nn.init.zeros_(self.final_proj.bias)
        self.bin_score = nn.Parameter(torch.tensor(float(cfg.dustbin_init)))  # SuperGlue eq. 8's alpha

    # -- backbone
    def _encode_views(self, rgb: torch.Tensor, pix: torch.Tensor, valid: torch.Tensor, pts: torch.Tensor,
                      nrm: torch.Tensor, R: torch.Tensor, scale: torch.Tensor | None,
                      nb: dict[str, torch.Tensor] | None = None) -> torch.Tensor:
        """Backbone + fusion of V independent views: rgb (V, 3, S, S), pix / valid (V, N), pts / nrm (V, N, 3),
        R (V, 3, 3) each view's rotation into its camera's orientation, scale (V,) or None, nb the views'
        neighbourhoods from the loader (``trainer.model.neighbours``; None: the backbone computes them) -> (V, N, C)."""
        c = self.cfg
        V, N = pix.shape
        with torch.autocast(device_type=rgb.device.type, enabled=False):  # geometry in full precision (mm in m)
            xyz = frame_agnostic_geometry(pts, valid, scale, R)
            feats = [xyz]
            n_rot = torch.einsum("vij,vnj->vni", R, nrm)  # normals in the view's camera orientation
            if c.use_normals:
                feats.append(n_rot)
        if c.use_rgb_points:
            feats.append(rgb.flatten(2).gather(2, pix[:, None].expand(V, 3, N)).transpose(1, 2))  # (V, N, 3)
        if c.point_descriptors == "fpfh":  # in each view's own frame (invariant), one block per scale
            for k in c.fpfh_knn:
                if k == 0:  # the stage-0 neighbourhoods
                    if nb is None:
                        nb = self.backbone.neighbours(xyz, pix, valid, rgb.shape[-1])
                    nbr = nb["nbr0"].long()
                else:
                    nbr = _nearest_valid(xyz, valid, int(k))
                ok = valid.gather(1, nbr.flatten(1)).view(nbr.shape)
                feats.append(fpfh(xyz, n_rot, nbr, ok) * FPFH_BINS)  # (V, N, 33): ~1 per bin for a flat histogram
        return self.fuse(self.backbone(rgb, xyz, torch.cat(feats, dim=-1), pix, valid, nb))  # (V, N, C)

    def _scale(self, batch, n: int) -> torch.Tensor | None:
        return batch.diameter_m[:, None].expand(-1, n).reshape(-1) if self.cfg.geom_scale == "diameter" else None

    def forward_features(self, batch, supports: SupportCache | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Per-point backbone features: support (B, k, N, C), query (B, N, C).

        Without ``supports``: one Siamese pass over the ``B * (1 + k)`` views. With ``supports``
        (``encode_supports`` of the same k views, computed once per object): only the B query views go through the
        backbone, every episode of the batch shares the cached support features. The views are independent
        (GroupNorm / LayerNorm), so both give the same features (up to float rounding).
        """
        B, k, N, _ = batch.support_points.shape
        S = batch.query_rgb.shape[-1]
        eye = torch.eye(3, device=batch.query_points.device, dtype=batch.support_points.dtype)
        nb = _episode_neighbours(batch)  # (B, 1 + k, ...) per key, query first, or None
        if supports is not None:
            q = self._encode_views(batch.query_rgb, batch.query_pix, batch.query_valid, batch.query_points,
                                   batch.query_normals, eye.expand(B, 3, 3), self._scale(batch, 1),
                                   None if nb is None else {n: t[:, 0] for n, t in nb.items()})
            if supports.feat.shape[:2] != (k, N):
                raise ValueError(f"supports: cached features of {tuple(supports.feat.shape[:2])} (views, points), "
                                 f"the batch has {(k, N)}")
            return supports.feat[None].expand(B, *supports.feat.shape), q
        V = B * (1 + k)
        rgb = torch.cat([batch.query_rgb[:, None], batch.support_rgb], dim=1).reshape(V, 3, S, S)
        pix = torch.cat([batch.query_pix[:, None], batch.support_pix], dim=1).reshape(V, N)
        valid = torch.cat([batch.query_valid[:, None], batch.support_valid], dim=1).reshape(V, N)
        # Query: camera frame already. Support: object frame -> its camera's orientation (see the module docstring).
        R = torch.cat([eye.expand(B, 1, 3, 3), batch.support_T_cam_obj[..., :3, :3]], dim=1).reshape(V, 3, 3)
        pts = torch.cat([batch.query_points[:, None], batch.support_points], dim=1).reshape(V, N, 3)
        nrm = torch.cat([batch.query_normals[:, None], batch.support_normals], dim=1).reshape(V, N, 3)
        nb = None if nb is None else {n: t.flatten(0, 1) for n, t in nb.items()}  # (V, ...)
        f = self._encode_views(rgb, pix, valid, pts, nrm, R, self._scale(batch, 1 + k), nb).view(B, 1 + k, N, -1)
        return f[:, 1:], f[:, 0]

    @torch.no_grad()
    def encode_supports(self, batch) -> SupportCache:
        """What depends only on the support views of the batch's first episode: their backbone features, computed
        once per object and passed to ``forward`` / ``predict`` for every query of that object (eval, predict)."""
        k, N = batch.support_points.shape[1:3]
        scale = batch.diameter_m[:1].expand(k) if self.cfg.geom_scale == "diameter" else None
        nb = _episode_neighbours(batch)
        f = self._encode_views(batch.support_rgb[0], batch.support_pix[0], batch.support_valid[0],
                               batch.support_points[0], batch.support_normals[0],
                               batch.support_T_cam_obj[0, :, :3, :3], scale,
                               None if nb is None else {n: t[0, 1:] for n, t in nb.items()})
        M = min(self.cfg.match_points or N, N)
        tr, vs = self.transformer, batch.support_valid[0, :, :M]
        side = tr.encode_side(f[:, :M], vs)
        oneway = None
        if self.cfg.head == "oneway":  # the head's whole support side is the object's: computed here, once
            sources, final = tr.support_path(side, vs, start=tr.num_leading_self)
            oneway = (sources, self.final_proj(final))
        return SupportCache(feat=f, valid=batch.support_valid[0], side=side, oneway=oneway)

    # -- dense prototypes + matching
    def forward_head(self, support_feat: torch.Tensor, query_feat: torch.Tensor, support_valid: torch.Tensor,
                     query_valid: torch.Tensor, supports: SupportCache | None = None) -> MatchOutput:
        """support_feat (B, k, N, C), query_feat (B, N, C), support_valid (B, k, N), query_valid (B, N).

        The transformer's leading self layers see one side only: they run once per support view and once per query
        (then the query's result is shared by its k pairs), not once per pair. ``supports``: the support views'
        result of those layers (and, for the oneway head, of its whole support side), cached per object
        (``encode_supports``)."""
        B, k, N, C = support_feat.shape
        M = min(self.cfg.match_points or N, N)
        vs = support_valid[:, :, :M]  # (B, k, M)
        vq = query_valid[:, :M]  # (B, M)
        ms = vs.reshape(B * k, M)
        mq = vq[:, None].expand(B, k, M).reshape(B * k, M)
        tr = self.transformer
        fq1 = tr.encode_side(query_feat[:, :M], vq)  # (B, M, C)
        if self.cfg.head == "oneway" and supports is not None:  # the object's whole support side, cached
            sources, ds, G = [t[None] for t in supports.oneway[0]], supports.oneway[1], 1
            ds = ds[None].expand(B, k, M, C).reshape(B * k, M, C)
        elif supports is None:
            fs = tr.encode_side(support_feat[:, :, :M].reshape(B * k, M, C), ms)  # (B*k, M, C): one row per pair
        else:
            fs = supports.side[None].expand(B, k, M, C).reshape(B * k, M, C)
        if self.cfg.head == "oneway":  # the views never see the query (ModelConfig.head): all but the query cacheable
            if supports is None:
                sources, final = tr.support_path(fs, ms, start=tr.num_leading_self)
                sources, ds, G = [t.view(B, k, M, C) for t in sources], self.final_proj(final), B
            fq1 = tr.query_path(fq1, vq, sources, vs[:G], start=tr.num_leading_self)
            dq = self.final_proj(fq1)[:, None].expand(B, k, M, C).reshape(B * k, M, C)
            return self._match(ds, dq, ms, mq, vs, vq, N)
        if self.cfg.head == "union":  # the query updated once from all k views (ModelConfig.head)
            fs, fq1 = tr.forward_union(fs.view(B, k, M, C), fq1, vs, vq, start=tr.num_leading_self)
            ds = self.final_proj(fs.reshape(B * k, M, C))
            dq = self.final_proj(fq1)[:, None].expand(B, k, M, C).reshape(B * k, M, C)
        else:
            fq = fq1[:, None].expand(B, k, M, C).reshape(B * k, M, C)
            fs, fq = tr(fs, fq, ms, mq, start=tr.num_leading_self)  # FS6D §3.3: self / cross / self attention
            ds, dq = self.final_proj(fs), self.final_proj(fq)  # (B*k, M, C)
        return self._match(ds, dq, ms, mq, vs, vq, N)

    def _match(self, ds: torch.Tensor, dq: torch.Tensor, ms: torch.Tensor, mq: torch.Tensor, vs: torch.Tensor,
               vq: torch.Tensor, N: int) -> MatchOutput:
        """Scores and Sinkhorn of the (B*k) pairs' final descriptors ds / dq (B*k, M, C), masks ms / mq (B*k, M)."""
        B, k, M = vs.shape
        C = ds.shape[-1]
        with torch.autocast(device_type=ds.device.type, enabled=False):  # scores in float32, as the Sinkhorn
            scores = torch.einsum("bmc,bnc->bmn", ds.float(), dq.float()) / C**0.5  # (B*k, M, M)  SuperGlue eq. 7
        log_P = log_optimal_transport(scores, self.bin_score, self.cfg.sinkhorn_iters, ms, mq,
                                      use_checkpoint=self.cfg.sinkhorn_checkpoint,
                                      impl=self.cfg.sinkhorn_impl)  # (B*k, M+1, M+1)
        return MatchOutput(log_assign=log_P.view(B, k, M + 1, M + 1), support_desc=ds.view(B, k, M, C),
                           query_desc=dq.view(B, k, M, C), support_valid=vs, query_valid=vq,
                           num_points=N, threshold=float(self.cfg.match_threshold),
                           top_k=int(self.cfg.match_top_k))

    def forward(self, batch, supports: SupportCache | None = None) -> MatchOutput:
        sup, qry = self.forward_features(batch, supports)
        out = self.forward_head(sup, qry, batch.support_valid, batch.query_valid, supports)
        if self.cfg.match_probability == "consensus":  # what the views' consensus needs (MatchOutput.query_prob)
            out = dataclasses.replace(out, probability="consensus",
                                      support_points=batch.support_points[:, :, :out.match_points],
                                      radius=batch.corr_threshold_m.reshape(-1))
        return out

    @torch.no_grad()
    def predict(self, batch, supports: SupportCache | None = None) -> torch.Tensor:
        """(B, k, N) int64 matches of the batch (-1 = none) by the model's own ``cfg.match_threshold``: what eval and
        predict use. ``supports``: ``encode_supports`` of the batch's support views (cached per object)."""
        return self(batch, supports).predict()


@torch.no_grad()
def _nearest_valid(xyz: torch.Tensor, valid: torch.Tensor, k: int) -> torch.Tensor:
    """(V, N, k) indices of each point's k nearest valid points of its view (itself excluded where the view has
    more than k valid points; fewer: repeated nearest ones, which ``fpfh`` counts once each as it does any list)."""
    N = xyz.shape[1]
    k = min(k, N - 1)
    idx = knn(xyz, xyz, k + 1, valid)  # the backbone's blocked kNN (bounded memory at large N), nearest first
    not_self = idx != torch.arange(N, device=idx.device)[None, :, None]
    return idx.gather(-1, torch.argsort((~not_self).to(torch.int8), dim=-1, stable=True)[..., :k])


def _episode_neighbours(batch) -> dict[str, torch.Tensor] | None:
    """The batch's loader-computed neighbourhoods (``Episode.neighbours``: (B, 1 + k, ...) per key, the query
    first), or None (the backbone computes them)."""
    return getattr(batch, "neighbours", None)


def ground_truth_matches(batch, M: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Ground-truth ``(match_s2q, match_q2s)`` (B, k, M) of the first M points of every view.

    M == N: the episode's own (``trainer.geometry.correspondence``). M < N: recomputed on the subsets with the same rule
    (mutual nearest neighbours within ``corr_threshold_m`` in the object frame; only on-object query points).
    """
    B, k, N, _ = batch.support_points.shape
    if M >= N:
        return batch.match_s2q, batch.match_q2s
    q_obj = query_points_object_frame(batch)[:, None, :M].expand(B, k, M, 3)
    vq = (batch.query_valid & batch.query_on_obj)[:, None, :M].expand(B, k, M)
    thr = batch.corr_threshold_m[:, None].expand(B, k)
    return mutual_nearest_matches_torch(batch.support_points[:, :, :M], q_obj, thr, batch.support_valid[:, :, :M], vq)


def _object_frame_distances(batch, M: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """(B, k, M, M) distances between the first M support points and the first M query points, both in the object
    frame (the query's through the ground-truth pose), with (B, M) on-object valid query points and (B, k, M) valid
    support points."""
    B, k = batch.support_points.shape[:2]
    sp = batch.support_points[:, :, :M].float()  # (B, k, M, 3) object frame
    qp = query_points_object_frame(batch)[:, :M].float()  # (B, M, 3) object frame under the ground-truth pose
    on_q = (batch.query_valid & batch.query_on_obj)[:, :M]  # (B, M)
    d = torch.cdist(sp.reshape(B, k * M, 3), qp).view(B, k, M, M)  # (B, k, M_s, M_q)
    return d, on_q, batch.support_valid[:, :, :M]


def radius_positive_rows(out: MatchOutput, batch, s2q: torch.Tensor) -> torch.Tensor:
    """(B, k, M) log-probability that each ground-truth-matched support point is assigned to *any* on-object query
    point within the correspondence radius of its true position (``logsumexp`` of those entries of the assignment),
    the exact partner included; -inf-free (the partner is always in the set). Rows without a match: their partner's
    entry as ``assignment_nll`` reads it (unused by the loss)."""
    M = out.match_points
    d, on_q, _ = _object_frame_distances(batch, M)
    pos = (d <= batch.corr_threshold_m.float()[:, None, None, None]) & on_q[:, None, None, :]  # (B, k, M, M)
    has = s2q >= 0
    pos |= torch.nn.functional.one_hot(s2q.clamp(min=0), M).bool() & has[..., None]  # the partner, whatever rounding
    inner = out.log_assign[..., :M, :M]
    return torch.logsumexp(inner.masked_fill(~pos, float("-inf")), dim=-1).where(has, inner[..., 0])


def ambiguous_unmatched(batch, s2q: torch.Tensor, q2s: torch.Tensor, M: int, margin: float
                        ) -> tuple[torch.Tensor, torch.Tensor]:
    """Unmatched points too close to the other view to call unmatched: (B, k, M) bool for support and query.

    A support point without a ground-truth partner whose nearest on-object query point is within ``margin`` times
    the correspondence radius (and such a query point, towards the nearest valid support point) is neither a match
    nor clearly a dustbin point: with sparse point samples its partner is often just one sample away. SuperGlue
    (Sarlin et al. 2020, §5) leaves these out of the loss (matched below 3 px, unmatched above 5 px); so does
    ``matching_loss`` with ``margin > 1``. ``margin <= 1``: none are ambiguous.
    """
    if margin <= 1.0:
        none = torch.zeros_like(s2q, dtype=torch.bool)
        return none, torch.zeros_like(q2s, dtype=torch.bool)
    d, on_q, vs = _object_frame_distances(batch, M)
    inf = torch.finfo(d.dtype).max
    d_s = d.masked_fill(~on_q[:, None, None, :], inf).amin(-1)  # (B, k, M) nearest on-object query point
    d_q = d.masked_fill(~vs[..., None], inf).amin(-2)  # (B, k, M) nearest valid support point of each query point
    r = margin * batch.corr_threshold_m.float()[:, None, None]
    return (s2q < 0) & (d_s <= r), (q2s < 0) & on_q[:, None] & (d_q <= r)


def matching_loss(out: MatchOutput, batch, balance: float = 0.0, unmatched_margin: float = 1.0,
                  positives: str = "exact") -> tuple[torch.Tensor, torch.Tensor]:
    """NLL of the ground-truth assignment over all (query, view) pairs (SuperGlue eq. 10, FS6D §3.3.4).

    Args:
        balance: 0 = ``assignment_nll`` (one mean over matched pairs, unmatched support points and unmatched query
            points, per pair), averaged over pairs; w in (0, 1) = ``w * matched + (1 - w) * unmatched``, each a mean
            over its own terms (``model.match_loss_balance``).
        unmatched_margin: unmatched points within this many correspondence radii of the other view are left out of
            the loss (``ambiguous_unmatched``; ``model.unmatched_margin``; 1 = every unmatched point is a dustbin
            term).
        positives: ``"exact"`` = a matched support point's term is ``-log P`` of its ground-truth partner (SuperGlue);
            ``"radius"`` = ``-log`` of the assignment mass on every on-object query point within the correspondence
            radius of its true position (``radius_positive_rows``; ``model.match_positives``): the partner is only
            the nearest of several points that count as correct, and the others are no negatives.

    Returns:
        ``(loss, gt_s2q)``: the scalar loss and the (B, k, M) ground truth it used.
    """
    s2q, q2s = ground_truth_matches(batch, out.match_points)
    B, k = s2q.shape[:2]
    amb_s, amb_q = ambiguous_unmatched(batch, s2q, q2s, out.match_points, unmatched_margin)
    vs = out.support_valid & ~amb_s  # (B, k, M)
    vq = out.query_valid[:, None].expand(B, k, -1) & ~amb_q  # (B, k, M)
    if positives == "exact" and not balance:
        return assignment_nll(out.log_assign, s2q, q2s, vs, vq).mean(), s2q  # (B, k) -> ()
    pos = vs & (s2q >= 0)
    neg_s, neg_q = vs & (s2q < 0), vq & (q2s < 0)
    n_pos, n_neg = pos.sum(-1), neg_s.sum(-1) + neg_q.sum(-1)  # (B, k) term counts
    if positives == "radius":
        matched = -(radius_positive_rows(out, batch, s2q) * pos).sum(-1)  # (B, k) sums
    elif positives == "exact":
        matched = assignment_nll(out.log_assign, s2q, q2s, pos, torch.zeros_like(vq)) * n_pos  # (B, k) sums
    else:
        raise ValueError(f"matching_loss: positives must be 'exact' or 'radius', got {positives!r}")
    unmatched = assignment_nll(out.log_assign, s2q, q2s, neg_s, vq) * n_neg
    if not balance:  # assignment_nll's means (all terms of a pair, then over pairs) with the radius rows
        return ((matched + unmatched) / (n_pos + n_neg).clamp(min=1)).mean(), s2q
    return (balance * matched.sum() / n_pos.sum().clamp(min=1)
            + (1.0 - balance) * unmatched.sum() / n_neg.sum().clamp(min=1)), s2q


@torch.no_grad()
def batch_match_counts(out: MatchOutput, batch, gt_s2q: torch.Tensor, threshold: float | None = None
                       ) -> MatchCounts:
    """Match counts of one batch against its ground truth ``gt_s2q`` (B, k, M) (``trainer.model.matching.match_counts``:
    precision / recall definitions there), predictions by ``predict_matches`` on the M matched points with the
    model's threshold (``out.threshold``); ``threshold`` only for another rule (0 = every mutual argmax)."""
    M = out.match_points
    threshold = out.threshold if threshold is None else threshold
    pred = predict_matches(out.log_assign, threshold, out.support_valid,
                           out.query_valid[:, None].expand_as(out.support_valid), out.top_k, out.query_prob())
    return match_counts(pred, gt_s2q, batch.support_points[:, :, :M], query_points_object_frame(batch)[:, :M],
                        batch.corr_threshold_m)


def build_model(cfg: TrainerConfig | ModelConfig) -> FS6DModel:
    return FS6DModel(cfg.model if isinstance(cfg, TrainerConfig) else cfg)


def count_parameters(model: nn.Module) -> dict[str, int]:
    """Trainable parameters per top-level child and in total."""
    out = {name: sum(p.numel() for p in m.parameters() if p.requires_grad) for name, m in model.named_children()}
    out["total"] = sum(p.numel() for p in model.parameters() if p.requires_grad)
    return out
