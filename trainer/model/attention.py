"""Linear attention and the dense-prototype transformer (FS6D §3.3, after LoFTR's ``loftr_module``).

FS6D (He et al., CVPR 2022, §3.3) enhances the per-point features of the support views (the *dense prototypes*)
and of the query with self-attention, cross-attention between support and query, and self-attention again, before
matching them. We use LoFTR's (Sun et al., CVPR 2021, §3.3) linear attention: with the feature map
``phi(x) = elu(x) + 1`` (Katharopoulos et al., ICML 2020, eq. 7) softmax attention is replaced by

    out_i = phi(q_i)^T (sum_j phi(k_j) v_j^T) / (phi(q_i)^T sum_j phi(k_j))               (Katharopoulos eq. 5)

which costs O(N) instead of O(N^2) in the number of points: the sums over keys are computed once. An encoder layer
is LoFTR's ``LoFTREncoderLayer``: multi-head projections, attention, merge, LayerNorm, an MLP on ``[x, message]``,
LayerNorm, residual. Padding points are masked: a masked query gets no message, a masked key/value contributes
nothing (its ``phi(k)`` and ``v`` are zeroed, as in LoFTR).

Shapes: B = batch (here: query/support-view pairs), L / S = query / source points, H = heads, D = head width.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F  # noqa: N812 (the universal torch idiom)
from torch import nn

__all__ = [
    "DensePrototypeTransformer",
    "LinearAttentionLayer",
    "elu_feature_map",
    "linear_attention",
]


def elu_feature_map(x: torch.Tensor) -> torch.Tensor:
    """``phi(x) = elu(x) + 1`` > 0 (Katharopoulos et al. 2020, eq. 7)."""
    return F.elu(x) + 1.0


def linear_attention(
    q: torch.Tensor,
    k: torch.Tensor,
    v: torch.Tensor,
    q_mask: torch.Tensor | None = None,
    kv_mask: torch.Tensor | None = None,
    eps: float = 1e-6,
) -> torch.Tensor:
    """Multi-head linear attention, O(L + S) (LoFTR ``LinearAttention``).

    Args:
        q: (B, L, H, D) queries. k: (B, S, H, D) keys. v: (B, S, H, Dv) values.
        q_mask: (B, L) bool, False = padding (gets a zero message). kv_mask: (B, S) bool, False = ignored.
        eps: added to the normaliser (a query whose keys are all masked gets 0, not NaN).

    Returns:
        (B, L, H, Dv). Computed in float32 even under autocast (the sums over S overflow fp16; LoFTR divides ``v``
        by S for the same reason, which we keep).
    """
    dtype = q.dtype
    work = torch.float32 if dtype in (torch.float16, torch.bfloat16) else dtype  # float64 stays float64 (tests)
    with torch.autocast(device_type=q.device.type, enabled=False):
        Q = elu_feature_map(q.to(work))
        K = elu_feature_map(k.to(work))
        v = v.to(work)
        if q_mask is not None:
            Q = Q * q_mask[:, :, None, None]
        if kv_mask is not None:
            K = K * kv_mask[:, :, None, None]
            v = v * kv_mask[:, :, None, None]
        v_length = v.shape[1]
        v = v / v_length  # keeps KV in range under low precision (LoFTR)
        KV = torch.einsum("bshd,bshv->bhdv", K, v)  # (B, H, D, Dv): sum_j phi(k_j) v_j^T
        Z = 1.0 / (torch.einsum("blhd,bhd->blh", Q, K.sum(dim=1)) + eps)  # (B, L, H): 1 / phi(q_i)^T sum_j phi(k_j)
        out = torch.einsum("blhd,bhdv,blh->blhv", Q, KV, Z) * v_length  # (B, L, H, Dv)
    return out.to(dtype)


class LinearAttentionLayer(nn.Module):
    """LoFTR's encoder layer: ``x + norm2(mlp([x, norm1(merge(attn(q(x), k(src), v(src))))]))``.

    Args:
        d_model: feature width C. num_heads: H (C % H == 0).
    """

    def __init__(self, d_model: int, num_heads: int) -> None:
        super().__init__()
        self.num_heads = num_heads
        self.head_dim = d_model // num_heads
        self.q_proj = nn.Linear(d_model, d_model, bias=False)
        self.k_proj = nn.Linear(d_model, d_model, bias=False)
        self.v_proj = nn.Linear(d_model, d_model, bias=False)
        self.merge = nn.Linear(d_model, d_model, bias=False)
        self.mlp = nn.Sequential(nn.Linear(2 * d_model, 2 * d_model, bias=False), nn.ReLU(inplace=True),
                                 nn.Linear(2 * d_model, d_model, bias=False))
        self.norm1 = nn.LayerNorm(d_model)
        self.norm2 = nn.LayerNorm(d_model)

    def forward(self, x: torch.Tensor, source: torch.Tensor, x_mask: torch.Tensor | None = None,
                source_mask: torch.Tensor | None = None, *, repeat: int = 1) -> torch.Tensor:
        """x: (B, L, C), source: (B / repeat, S, C), masks (B, L) / (B / repeat, S) bool -> (B, L, C).
        ``repeat``: each source serves ``repeat`` consecutive rows of x (projected once, not once per row)."""
        B, L, C = x.shape
        H, D = self.num_heads, self.head_dim
        q = self.q_proj(x).view(B, L, H, D)  # (B, L, H, D)
        k = self.k_proj(source).view(B // repeat, -1, H, D)  # (B / repeat, S, H, D)
        v = self.v_proj(source).view(B // repeat, -1, H, D)
        if repeat > 1:
            k, v = (t.repeat_interleave(repeat, dim=0) for t in (k, v))
            if source_mask is not None:
                source_mask = source_mask.repeat_interleave(repeat, dim=0)
        msg = linear_attention(q, k, v, x_mask, source_mask).reshape(B, L, C)  # (B, L, C)
        msg = self.norm1(self.merge(msg))
        msg = self.norm2(self.mlp(torch.cat([x, msg], dim=-1)))
        return x + msg


class DensePrototypeTransformer(nn.Module):
    """Self / cross attention between support and query point features (FS6D §3.3, LoFTR ``LocalFeatureTransformer``).

    ``layer_names`` e.g. ``["self", "cross", "self"]``. A ``"self"`` layer updates each side from itself; a
    ``"cross"`` layer updates the support from the query, then the query from the updated support (one set of
    weights for both directions, as LoFTR: the matching problem is symmetric).
    """

    def __init__(self, d_model: int, num_heads: int, layer_names: list[str]) -> None:
        super().__init__()
        self.layer_names = list(layer_names)
        self.layers = nn.ModuleList([LinearAttentionLayer(d_model, num_heads) for _ in self.layer_names])
        for p in self.parameters():
            if p.dim() > 1:
                nn.init.xavier_uniform_(p)

    @property
    def num_leading_self(self) -> int:
        """How many layers come before the first ``"cross"``: they see one side only, so they can run once per
        support view / query rather than once per (query, view) pair (``encode_side``)."""
        n = 0
        while n < len(self.layer_names) and self.layer_names[n] == "self":
            n += 1
        return n

    def encode_side(self, feat: torch.Tensor, mask: torch.Tensor | None = None) -> torch.Tensor:
        """The leading self layers on one side alone: feat (B, N, C), mask (B, N) -> (B, N, C)."""
        for layer in self.layers[: self.num_leading_self]:
            feat = layer(feat, feat, mask, mask)
        return feat

    def forward_union(self, feat_s: torch.Tensor, feat_q: torch.Tensor, mask_s: torch.Tensor, mask_q: torch.Tensor,
                      *, start: int = 0) -> tuple[torch.Tensor, torch.Tensor]:
        """The ``"union"`` head (``ModelConfig.head``): feat_s (B, k, Ns, C) the k views, feat_q (B, Nq, C) one query
        each, masks (B, k, Ns) / (B, Nq) -> the updated (B, k, Ns, C), (B, Nq, C). A view is updated from the query
        as in a pair; the query once per layer, a cross layer's from the union of the k updated views' points."""
        B, k, Ns, C = feat_s.shape
        fs, ms = feat_s.reshape(B * k, Ns, C), mask_s.reshape(B * k, Ns)
        for layer, name in list(zip(self.layers, self.layer_names, strict=True))[start:]:
            if name == "self":
                fs = layer(fs, fs, ms, ms)
                feat_q = layer(feat_q, feat_q, mask_q, mask_q)
            else:  # "cross"
                fs = layer(fs, feat_q, ms, mask_q, repeat=k)  # the query's keys / values projected once
                feat_q = layer(feat_q, fs.reshape(B, k * Ns, C), mask_q, mask_s.reshape(B, k * Ns))
        return fs.view(B, k, Ns, C), feat_q

    def support_path(self, feat_s: torch.Tensor, mask_s: torch.Tensor, *, start: int = 0
                     ) -> tuple[list[torch.Tensor], torch.Tensor]:
        """The ``"oneway"`` head's support side (``ModelConfig.head``): feat_s (V, Ns, C) views, mask (V, Ns) ->
        (the views' features entering each cross layer, a list of (V, Ns, C); the final (V, Ns, C)). A self layer
        updates each view from itself, a cross layer leaves the views as they are (it updates the query only, from
        them): nothing here depends on the query, so eval computes it once per object."""
        sources = []
        for layer, name in list(zip(self.layers, self.layer_names, strict=True))[start:]:
            if name == "self":
                feat_s = layer(feat_s, feat_s, mask_s, mask_s)
            else:  # "cross"
                sources.append(feat_s)
        return sources, feat_s

    def query_path(self, feat_q: torch.Tensor, mask_q: torch.Tensor, sources: list[torch.Tensor],
                   mask_s: torch.Tensor, *, start: int = 0) -> torch.Tensor:
        """The ``"oneway"`` head's query side: feat_q (B, Nq, C), mask_q (B, Nq); ``sources`` ``support_path``'s
        list, each (G, k, Ns, C) with mask_s (G, k, Ns), G = B (one set of views per query) or 1 (one set shared by
        all B queries: projected once) -> (B, Nq, C). A self layer updates the query from itself, a cross layer from
        the union of its k views' points."""
        B = feat_q.shape[0]
        G, k, Ns, C = sources[0].shape if sources else (B, 0, 0, feat_q.shape[-1])
        src = iter(sources)
        for layer, name in list(zip(self.layers, self.layer_names, strict=True))[start:]:
            if name == "self":
                feat_q = layer(feat_q, feat_q, mask_q, mask_q)
            else:  # "cross"
                feat_q = layer(feat_q, next(src).reshape(G, k * Ns, C), mask_q, mask_s.reshape(G, k * Ns),
                               repeat=B // G)
        return feat_q

    def forward(self, feat_s: torch.Tensor, feat_q: torch.Tensor, mask_s: torch.Tensor | None = None,
                mask_q: torch.Tensor | None = None, *, start: int = 0
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """feat_s: (B, Ns, C), feat_q: (B, Nq, C), masks (B, Ns) / (B, Nq) bool -> the updated pair.
        ``start``: skip the first ``start`` layers (leading self layers already applied by ``encode_side``)."""
        for layer, name in list(zip(self.layers, self.layer_names, strict=True))[start:]:
            if name == "self":
                feat_s = layer(feat_s, feat_s, mask_s, mask_s)
                feat_q = layer(feat_q, feat_q, mask_q, mask_q)
            else:  # "cross"
                feat_s = layer(feat_s, feat_q, mask_s, mask_q)
                feat_q = layer(feat_q, feat_s, mask_q, mask_s)
        return feat_s, feat_q
