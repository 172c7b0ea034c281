"""FFB6D-style RGB-D backbone: a CNN on the crop and a RandLA-Net on the points, fused both ways at every stage.

FFB6D (He et al., CVPR 2021, §3.2, Fig. 2) extracts per-point features with two encoder-decoder branches, a CNN on
the RGB image and a point network (RandLA-Net, Hu et al., CVPR 2020) on the point cloud, and exchanges features
after every encoder and decoder stage ("full flow bidirectional fusion"). FS6D (He et al., CVPR 2022, §3.3) uses
it, with one set of weights for the support views and the query (Siamese). Here, in plain PyTorch:

* **CNN** (ResNet-style, ``cnn_widths`` / ``cnn_depths``): a stride-2 stem, encoder stage s at stride ``2 ** (s+1)``
  (BasicBlocks, GroupNorm: per-sample statistics, so train and eval behave alike and views never mix), a U-Net
  decoder back to stride 2 with skip connections, and a head at crop resolution (S x S).
* **Point net** (RandLA-Net, ``point_widths``): stage s holds ``ceil(N / ratio ** s)`` points -- stage 0 all N
  points in their order, stage s >= 1 a prefix of the valid-first order (the points are a uniform random sample
  already, so a prefix *is* RandLA's random sampling, and valid points come first so every stage keeps some).
  Each stage is RandLA's dilated residual block: local spatial encoding of the k nearest neighbours (relative
  position ``[d, p_i - p_k, p_i, p_k]``, RandLA eq. 1) + attentive pooling (softmax scores per channel, eq. 2-3),
  twice, with a shortcut. Down-sampling max-pools each kept point's neighbours of the previous stage; up-sampling
  copies the nearest coarser point's feature (RandLA's nearest interpolation).
* **Fusion** after every encoder and decoder stage (FFB6D §3.2): *pixel -> point* gathers, for each point, the CNN
  feature of its pixel's cell at the stage's stride (``*_pix`` = ``r * S + c``; cell ``(r * H_s // S,
  c * W_s // S)``); *point -> pixel* max-pools, for each cell of the stage's feature map, the features of its
  ``fusion_knn`` nearest valid points in image space (cell centre vs the points' pixel centres, in crop pixels).
  Each side adds an MLP of ``[own, gathered]`` (residual). ``fusion="3d"`` finds both neighbourhoods in 3D, as
  FFB6D does, from the stage's kNN graph (``nbr{s}``, no extra search): a point max-pools the cells of its
  ``fusion_knn`` nearest points in 3D (itself first), a cell the features of the ``fusion_knn`` 3D neighbours of its
  nearest point in the image, so a cell on the object's silhouette pools object points, not the table's behind it.

Neighbourhoods are indices only: the data loader computes them per view (``trainer.model.neighbours``, a k-d tree)
and ``forward`` takes them; without them it computes them itself (``FFB6DBackbone.neighbours``: ``torch.cdist`` +
``topk`` in chunks, ``knn``, under ``no_grad``). Padding points
(``valid`` False) are never anyone's neighbour (unless a cloud has fewer valid points than k: then the extra
neighbours are masked out of the pooling).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F  # noqa: N812 (the universal torch idiom)
from torch import nn

from trainer.model.neighbours import cnn_map_sizes

__all__ = [
    "BasicBlock",
    "BidirectionalFusion",
    "FFB6DBackbone",
    "LocalFeatureAggregation",
    "cell_point_neighbours",
    "fusion_neighbourhoods_3d",
    "gather_rows",
    "knn",
    "stage_cells",
]

#: Upper bound on the elements of one distance block in ``knn`` (chunks over queries keep memory bounded).
KNN_BLOCK_ELEMS = 2**26


# ----------------------------------------------------------------------------------------------------- helpers
def _groups(c: int) -> int:
    """GroupNorm groups: as many as possible up to 32 with at least 4 channels each."""
    return max(g for g in (1, 2, 4, 8, 16, 32) if c % g == 0 and (c // g >= 4 or g == 1))


@torch.no_grad()
def knn(query: torch.Tensor, ref: torch.Tensor, k: int, ref_valid: torch.Tensor | None = None,
        block_elems: int = KNN_BLOCK_ELEMS) -> torch.Tensor:
    """Indices of the k nearest ``ref`` points of every ``query`` point (Euclidean), invalid refs last.

    Args:
        query: (V, M, D). ref: (V, N, D). k: neighbours (clamped to N). ref_valid: (V, N) bool.

    Returns:
        (V, M, min(k, N)) int64 indices into ``ref``, nearest first.
    """
    V, M, _ = query.shape
    N = ref.shape[1]
    k = min(int(k), N)
    chunk = max(1, block_elems // max(1, V * N))
    out = []
    for m0 in range(0, M, chunk):
        d = torch.cdist(query[:, m0:m0 + chunk].float(), ref.float())  # (V, m, N)
        if ref_valid is not None:
            d = d.masked_fill(~ref_valid[:, None, :], float("inf"))
        out.append(d.topk(k, dim=-1, largest=False).indices)
    return torch.cat(out, dim=1)


def gather_rows(x: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """x: (V, N, C), idx: (V, *I) int64 -> (V, *I, C) with ``out[v, i] = x[v, idx[v, i]]``."""
    V, _, C = x.shape
    flat = idx.reshape(V, -1)
    out = x.gather(1, flat[..., None].expand(V, flat.shape[1], C))
    return out.view(*idx.shape, C)


def _masked_max(x: torch.Tensor, ok: torch.Tensor) -> torch.Tensor:
    """x: (V, M, K, C), ok: (V, M, K) bool -> (V, M, C) max over the valid K (0 where none is valid)."""
    low = torch.finfo(x.dtype).min
    m = x.masked_fill(~ok[..., None], low).amax(dim=2)
    return torch.where(ok.any(dim=2)[..., None], m, torch.zeros_like(m))


def stage_cells(pix: torch.Tensor, S: int, H: int, W: int) -> torch.Tensor:
    """(V, M) flat crop indices ``r * S + c`` -> (V, M) flat indices of their cells in an (H, W) map of the crop."""
    r = torch.div(pix, S, rounding_mode="floor")
    c = pix - r * S
    return (r * H // S) * W + (c * W // S)


@torch.no_grad()
def cell_point_neighbours(pix: torch.Tensor, valid: torch.Tensor, S: int, H: int, W: int,
                          k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The k nearest valid points (in image space) of every cell of an (H, W) map of an S x S crop.

    Returns:
        idx (V, H*W, k') int64 point indices, ok (V, H*W, k') bool (False: a padding point, only where a view has
        fewer than k valid points), k' = min(k, M).
    """
    V = pix.shape[0]
    r = torch.div(pix, S, rounding_mode="floor")
    pts = torch.stack([r, pix - r * S], dim=-1).float() + 0.5  # (V, M, 2) pixel centres, crop pixels
    ii = (torch.arange(H, device=pix.device, dtype=torch.float32) + 0.5) * (S / H)
    jj = (torch.arange(W, device=pix.device, dtype=torch.float32) + 0.5) * (S / W)
    cells = torch.stack(torch.meshgrid(ii, jj, indexing="ij"), dim=-1).reshape(1, H * W, 2).expand(V, -1, -1)
    idx = knn(cells, pts, k, valid)  # (V, H*W, k')
    return idx, valid.gather(1, idx.reshape(V, -1)).view(idx.shape)


def fusion_neighbourhoods_3d(own_cell: torch.Tensor, cell_nbr: torch.Tensor, cell_ok: torch.Tensor,
                             nbr: torch.Tensor, nbr_ok: torch.Tensor, k: int) -> tuple[torch.Tensor, ...]:
    """``fusion="3d"``'s neighbourhoods of one stage from its kNN graph (the module docstring).

    Args:
        own_cell: (V, M) each point's cell. cell_nbr / cell_ok: (V, H*W, Kf) each cell's nearest points in the image
            (``cell_point_neighbours``), nearest first. nbr / nbr_ok: (V, M, K) each point's nearest points in 3D,
            itself first. k: how many 3D neighbours each side pools.

    Returns:
        ``(point_cells, cell_points, cell_points_ok, point_cells_ok)``: (V, M, k') the cells of each point's k
        nearest points in 3D and which count, (V, H*W, k') the k 3D neighbours of each cell's nearest image point
        and which count (none for a cell without a valid point), k' = min(k, K).
    """
    p_nbr, p_ok = nbr[..., :k], nbr_ok[..., :k]  # (V, M, k')
    anchor = cell_nbr[..., 0]  # (V, H*W) each cell's nearest point in the image
    c3 = gather_rows(p_nbr, anchor)  # (V, H*W, k')
    c3_ok = gather_rows(p_ok, anchor) & cell_ok[..., :1]
    return own_cell.gather(1, p_nbr.flatten(1)).view(p_nbr.shape), c3, c3_ok, p_ok


# ------------------------------------------------------------------------------------------------- CNN blocks
class ConvGNAct(nn.Sequential):
    def __init__(self, c_in: int, c_out: int, k: int = 3, stride: int = 1, act: bool = True) -> None:
        layers: list[nn.Module] = [nn.Conv2d(c_in, c_out, k, stride, k // 2, bias=False),
                                   nn.GroupNorm(_groups(c_out), c_out)]
        if act:
            layers.append(nn.ReLU(inplace=True))
        super().__init__(*layers)


class BasicBlock(nn.Module):
    """ResNet's basic block (He et al. 2016) with GroupNorm: ``relu(conv-gn-relu-conv-gn(x) + shortcut(x))``."""

    def __init__(self, c_in: int, c_out: int, stride: int = 1) -> None:
        super().__init__()
        self.body = nn.Sequential(ConvGNAct(c_in, c_out, 3, stride), ConvGNAct(c_out, c_out, 3, 1, act=False))
        self.shortcut = (nn.Identity() if stride == 1 and c_in == c_out
                         else ConvGNAct(c_in, c_out, 1, stride, act=False))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return F.relu(self.body(x) + self.shortcut(x))


def _cnn_stage(c_in: int, c_out: int, depth: int, stride: int) -> nn.Sequential:
    return nn.Sequential(BasicBlock(c_in, c_out, stride), *[BasicBlock(c_out, c_out) for _ in range(depth - 1)])


# ----------------------------------------------------------------------------------------------- point blocks
class PointMLP(nn.Sequential):
    """Shared per-point ``Linear -> LayerNorm -> LeakyReLU(0.2)`` on (..., C) (RandLA's shared MLP; LayerNorm keeps
    points and views independent of each other and of padding)."""

    def __init__(self, c_in: int, c_out: int, act: bool = True) -> None:
        layers: list[nn.Module] = [nn.Linear(c_in, c_out, bias=False), nn.LayerNorm(c_out)]
        if act:
            layers.append(nn.LeakyReLU(0.2, inplace=True))
        super().__init__(*layers)


class AttentivePooling(nn.Module):
    """RandLA-Net attentive pooling (eq. 2-3): per-channel softmax scores over the K neighbours, weighted sum, MLP."""

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        self.score = nn.Linear(c_in, c_in, bias=False)
        self.mlp = PointMLP(c_in, c_out)

    def forward(self, f: torch.Tensor, ok: torch.Tensor) -> torch.Tensor:
        """f: (V, M, K, C), ok: (V, M, K) bool -> (V, M, C_out)."""
        s = self.score(f).masked_fill(~ok[..., None], -1e4)  # padding neighbours get no weight
        w = torch.softmax(s, dim=2)  # (V, M, K, C)
        return self.mlp((w * f).sum(dim=2))


def relative_position_encoding(xyz: torch.Tensor, nbr: torch.Tensor) -> torch.Tensor:
    """RandLA eq. 1: xyz (V, M, 3), nbr (V, M, K) -> (V, M, K, 10) ``[|p_i - p_k|, p_i - p_k, p_i, p_k]``."""
    p_k = gather_rows(xyz, nbr)  # (V, M, K, 3)
    p_i = xyz[:, :, None].expand_as(p_k)
    rel = p_i - p_k
    dist = torch.sqrt((rel * rel).sum(-1, keepdim=True) + 1e-12)
    return torch.cat([dist, rel, p_i, p_k], dim=-1)


class LocalFeatureAggregation(nn.Module):
    """RandLA-Net's dilated residual block: two (local spatial encoding + attentive pooling) units and a shortcut.

    c_out must be a multiple of 4 (the block works at c_out / 4 and c_out / 2 inside, as RandLA's d_out / 2).
    """

    def __init__(self, c_in: int, c_out: int) -> None:
        super().__init__()
        d = c_out // 2
        self.mlp1 = PointMLP(c_in, d // 2)
        self.pos1 = PointMLP(10, d // 2)
        self.att1 = AttentivePooling(d, d // 2)
        self.pos2 = PointMLP(d // 2, d // 2)
        self.att2 = AttentivePooling(d, d)
        self.mlp2 = PointMLP(d, c_out, act=False)
        self.shortcut = PointMLP(c_in, c_out, act=False)

    def forward(self, xyz: torch.Tensor, f: torch.Tensor, nbr: torch.Tensor, ok: torch.Tensor) -> torch.Tensor:
        """xyz (V, M, 3), f (V, M, C_in), nbr (V, M, K) neighbour indices, ok (V, M, K) -> (V, M, C_out)."""
        f_xyz = self.pos1(relative_position_encoding(xyz, nbr))  # (V, M, K, d/2)
        f_pc = self.mlp1(f)  # (V, M, d/2)
        agg = self.att1(torch.cat([gather_rows(f_pc, nbr), f_xyz], dim=-1), ok)  # (V, M, d/2)
        f_xyz = self.pos2(f_xyz)
        agg = self.att2(torch.cat([gather_rows(agg, nbr), f_xyz], dim=-1), ok)  # (V, M, d)
        return F.leaky_relu(self.mlp2(agg) + self.shortcut(f), 0.2)


# ------------------------------------------------------------------------------------------------------ fusion
class BidirectionalFusion(nn.Module):
    """FFB6D's bidirectional fusion at one stage: pixel -> point by gathering, point -> pixel by nearest points."""

    def __init__(self, c_img: int, c_pt: int) -> None:
        super().__init__()
        self.pt2img = ConvGNAct(c_img + c_pt, c_img, 1)
        self.img2pt = PointMLP(c_pt + c_img, c_pt)

    def forward(self, x: torch.Tensor, p: torch.Tensor, cell: torch.Tensor, cell_nbr: torch.Tensor,
                cell_ok: torch.Tensor, point_cells_ok: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """x (V, Ci, H, W) image features, p (V, M, Cp) point features, cell (V, M) each point's cell -- or, with
        ``point_cells_ok``, (V, M, Kf) cells each point max-pools, and (V, M, Kf) bool which of them count --,
        cell_nbr / cell_ok (V, H*W, Kf) each cell's points -> the fused (x, p)."""
        V, Ci, H, W = x.shape
        img = x.flatten(2).transpose(1, 2)  # (V, H*W, Ci)
        if point_cells_ok is None:
            g_img = gather_rows(img, cell)  # (V, M, Ci): pixel -> point, the point's own cell
        else:
            g_img = _masked_max(gather_rows(img, cell), point_cells_ok)  # (V, M, Ci): max over the point's cells
        g_pt = _masked_max(gather_rows(p, cell_nbr), cell_ok)  # (V, H*W, Cp): point -> pixel
        g_pt = g_pt.transpose(1, 2).reshape(V, -1, H, W)  # (V, Cp, H, W)
        x_new = x + self.pt2img(torch.cat([x, g_pt], dim=1))
        p_new = p + self.img2pt(torch.cat([p, g_img], dim=-1))
        return x_new, p_new


# ---------------------------------------------------------------------------------------------------- backbone
class FFB6DBackbone(nn.Module):
    """Siamese RGB-D feature extractor (see the module docstring); ``out_dim = cnn_widths[0] + point_widths[0]``.

    Args:
        cnn_widths / cnn_depths / point_widths: per stage (same length). point_ratio: sub-sampling per stage.
        knn: RandLA neighbours. fusion_knn: nearest points per cell (point -> pixel). in_point_features: F.
    """

    def __init__(self, cnn_widths: list[int], cnn_depths: list[int], point_widths: list[int], point_ratio: int,
                 knn: int, fusion_knn: int, in_point_features: int, fusion: str = "image") -> None:
        super().__init__()
        if fusion not in ("image", "3d"):
            raise ValueError(f"FFB6DBackbone: fusion must be 'image' or '3d', got {fusion!r}")
        self.fusion = fusion
        cw, pw = list(cnn_widths), list(point_widths)
        n = len(cw)
        self.num_stages = n
        self.point_ratio = int(point_ratio)
        self.k = int(knn)
        self.fusion_k = int(fusion_knn)
        self.stem = ConvGNAct(3, cw[0], 3, stride=2)
        self.cnn_enc = nn.ModuleList([_cnn_stage(cw[max(s - 1, 0)], cw[s], cnn_depths[s], 1 if s == 0 else 2)
                                      for s in range(n)])
        self.pt_stem = PointMLP(in_point_features, pw[0] // 2)
        self.pt_enc = nn.ModuleList([LocalFeatureAggregation(pw[s - 1] if s else pw[0] // 2, pw[s]) for s in range(n)])
        self.fuse_enc = nn.ModuleList([BidirectionalFusion(cw[s], pw[s]) for s in range(n)])
        self.cnn_dec = nn.ModuleList([ConvGNAct(cw[s + 1] + cw[s], cw[s], 3) for s in range(n - 1)])
        self.pt_dec = nn.ModuleList([PointMLP(pw[s + 1] + pw[s], pw[s]) for s in range(n - 1)])
        self.fuse_dec = nn.ModuleList([BidirectionalFusion(cw[s], pw[s]) for s in range(n - 1)])
        self.cnn_head = ConvGNAct(cw[0], cw[0], 3)
        self.out_dim = cw[0] + pw[0]

    def stage_sizes(self, N: int) -> list[int]:
        return [max(1, math.ceil(N / self.point_ratio**s)) for s in range(self.num_stages)]

    def _stages(self, xyz: torch.Tensor, pix: torch.Tensor, valid: torch.Tensor) -> tuple[list, list, list]:
        """Point hierarchy: stage 0 = all points, stage s = the first N_s of the valid-first order: per stage the
        (V, N_s, 3) points, (V, N_s) pixels and (V, N_s) validity."""
        order = torch.argsort((~valid).to(torch.int8), dim=1, stable=True)  # (V, N)
        sizes = self.stage_sizes(xyz.shape[1])
        P_xyz, P_pix, P_ok = [xyz], [pix], [valid]
        for s in range(1, self.num_stages):
            idx = order[:, : sizes[s]]  # (V, N_s)
            P_xyz.append(gather_rows(xyz, idx))
            P_pix.append(pix.gather(1, idx))
            P_ok.append(valid.gather(1, idx))
        return P_xyz, P_pix, P_ok

    @torch.no_grad()
    def neighbours(self, xyz: torch.Tensor, pix: torch.Tensor, valid: torch.Tensor, S: int) -> dict[str, torch.Tensor]:
        """Every neighbourhood of V views (``trainer.model.neighbours.view_neighbours``'s keys, with a leading V):
        what ``forward`` computes when the loader did not (``torch.cdist`` + ``topk``, ``knn``)."""
        P_xyz, P_pix, P_ok = self._stages(xyz, pix, valid)
        maps = cnn_map_sizes(S, self.num_stages)
        out = {}
        for s in range(self.num_stages):
            out[f"nbr{s}"] = knn(P_xyz[s], P_xyz[s], self.k, P_ok[s])  # (V, N_s, K)
            if s > 0:
                out[f"down{s}"] = knn(P_xyz[s], P_xyz[s - 1], self.k, P_ok[s - 1])  # (V, N_s, K) in stage s-1
                out[f"up{s}"] = knn(P_xyz[s - 1], P_xyz[s], 1, P_ok[s])[..., 0]  # (V, N_{s-1}) nearest in stage s
            out[f"cell{s}"] = cell_point_neighbours(P_pix[s], P_ok[s], S, maps[s], maps[s], self.fusion_k)[0]
        return out

    def forward(self, rgb: torch.Tensor, xyz: torch.Tensor, feats: torch.Tensor, pix: torch.Tensor,
                valid: torch.Tensor, neighbours: dict[str, torch.Tensor] | None = None) -> torch.Tensor:
        """Per-point features of V views.

        Args:
            rgb: (V, 3, S, S) normalised crops. xyz: (V, N, 3) frame-agnostic geometry (``trainer.model.net``).
            feats: (V, N, F) per-point input features. pix: (V, N) flat crop index. valid: (V, N) bool.
            neighbours: the views' neighbourhoods (``neighbours``' keys; int32 or int64) when the loader computed
                them (``trainer.model.neighbours``); None: computed here.

        Returns:
            (V, N, out_dim): the CNN head's feature at each point's pixel, concatenated with the point branch's.
        """
        V, N, _ = xyz.shape
        S = rgb.shape[-1]
        n = self.num_stages
        nb = self.neighbours(xyz, pix, valid, S) if neighbours is None else neighbours
        P_xyz, P_pix, P_ok = self._stages(xyz, pix, valid)
        maps = cnn_map_sizes(S, n)
        if neighbours is not None:  # computed elsewhere: for this network's k, stages and crop size?
            sz = self.stage_sizes(N)
            want = {f"nbr{s}": (V, sz[s], min(self.k, sz[s])) for s in range(n)}
            want.update({f"down{s}": (V, sz[s], min(self.k, sz[s - 1])) for s in range(1, n)})
            want.update({f"up{s}": (V, sz[s - 1]) for s in range(1, n)})
            want.update({f"cell{s}": (V, maps[s] ** 2, min(self.fusion_k, sz[s])) for s in range(n)})
            got = {k: tuple(v.shape) for k, v in neighbours.items()}
            if got != want:
                raise ValueError(f"neighbourhoods of shapes {got} do not fit this backbone (expected {want}): were "
                                 "they computed for another model config (trainer.model.neighbours.NeighbourSpec)?")

        def ok(s: int, i: torch.Tensor) -> torch.Tensor:  # (V, M, K) indices into stage s -> are they valid points
            return P_ok[s].gather(1, i.flatten(1)).view(i.shape)

        nbr = [nb[f"nbr{s}"].long() for s in range(n)]
        down = [None] + [nb[f"down{s}"].long() for s in range(1, n)]
        up = [None] + [nb[f"up{s}"].long() for s in range(1, n)]
        nbr_ok = [ok(s, nbr[s]) for s in range(n)]
        down_ok = [None] + [ok(s - 1, down[s]) for s in range(1, n)]
        cells = []
        kf = self.fusion_k
        for s in range(n):
            c = nb[f"cell{s}"].long()
            own = stage_cells(P_pix[s], S, maps[s], maps[s])  # (V, N_s) each point's cell
            if self.fusion == "image":
                cells.append((own, c, ok(s, c)))
                continue
            cells.append(fusion_neighbourhoods_3d(own, c, ok(s, c), nbr[s], nbr_ok[s], kf))

        def cell_maps(s: int, H: int, W: int) -> tuple[torch.Tensor, ...]:
            if (H, W) != (maps[s], maps[s]):
                raise AssertionError(f"stage {s}: CNN map {(H, W)}, neighbourhoods for {(maps[s], maps[s])}")
            return cells[s]

        # Encoders, fused after every stage.
        x = self.stem(rgb)  # (V, cw0, S/2, S/2)
        p = self.pt_stem(feats)  # (V, N, pw0/2)
        skips = []
        for s in range(n):
            x = self.cnn_enc[s](x)  # (V, cw_s, H_s, W_s), stride 2^(s+1)
            if s > 0:
                p = _masked_max(gather_rows(p, down[s]), down_ok[s])  # (V, N_s, C): RandLA down-sampling
            p = self.pt_enc[s](P_xyz[s], p, nbr[s], nbr_ok[s])  # (V, N_s, pw_s)
            x, p = self.fuse_enc[s](x, p, *cell_maps(s, x.shape[-2], x.shape[-1]))
            skips.append((x, p))
        # Decoders (U-Net skips), fused after every stage.
        for s in reversed(range(n - 1)):
            skip_x, skip_p = skips[s]
            x = F.interpolate(x, size=skip_x.shape[-2:], mode="bilinear", align_corners=False)
            x = self.cnn_dec[s](torch.cat([x, skip_x], dim=1))  # (V, cw_s, H_s, W_s)
            p = self.pt_dec[s](torch.cat([gather_rows(p, up[s + 1]), skip_p], dim=-1))  # (V, N_s, pw_s)
            x, p = self.fuse_dec[s](x, p, *cell_maps(s, x.shape[-2], x.shape[-1]))
        x = self.cnn_head(F.interpolate(x, size=(S, S), mode="bilinear", align_corners=False))  # (V, cw0, S, S)
        f_img = gather_rows(x.flatten(2).transpose(1, 2), pix)  # (V, N, cw0): each point's pixel
        return torch.cat([f_img, p], dim=-1)  # (V, N, cw0 + pw0)
