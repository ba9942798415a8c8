"""k-nearest neighbours in plain PyTorch (no pytorch3d), memory-bounded on CPU.

Points are [B, N, 3]; the result ``idx`` [B, N, k] (long) lists, for each query point, its k nearest
points in ascending distance, the point itself first (distance 0). The distance matrix is built in
chunks of query points so that at most ``max_chunk_bytes`` are alive at once, whatever N is.
"""

from __future__ import annotations

import torch


def knn(points: torch.Tensor, k: int, max_chunk_bytes: int = 64 * 2**20) -> torch.Tensor:
    """Indices of the k nearest neighbours of every point, self included: [B, N, 3] -> [B, N, k]."""
    if points.dim() != 3 or points.shape[-1] != 3:
        raise ValueError(f"knn expects points of shape [B, N, 3], got {tuple(points.shape)}")
    b, n, _ = points.shape
    if n < k:
        raise ValueError(f"point cloud has {n} points, but the kNN graph needs at least k={k}")
    with torch.no_grad(), torch.autocast(points.device.type, enabled=False):
        # Never under autocast: in bfloat16 the ranking below keeps 8 bits and near neighbours swap.
        # Per query q the ranking of ||q - p||² equals that of ||p||² - 2 q·p (||q||² is the same for
        # every p): one product of [q, 1] with [-2p, ||p||²] gives it, with no extra pass.
        ones = torch.ones_like(points[..., :1])
        queries = torch.cat([points, ones], dim=-1)  # [B, N, 4]
        keys = torch.cat([-2.0 * points, (points * points).sum(-1, keepdim=True)], dim=-1).transpose(1, 2)  # [B, 4, N]
        per_row = max(1, b * n * points.element_size())
        chunk = max(1, min(n, max_chunk_bytes // per_row))
        out = []
        for start in range(0, n, chunk):
            d = torch.bmm(queries[:, start : start + chunk], keys)  # [B, chunk, N]
            # the query itself first, whatever the rounding (and ahead of exact duplicates)
            d.diagonal(offset=start, dim1=1, dim2=2).fill_(float("-inf"))
            out.append(d.topk(k, dim=-1, largest=False, sorted=True).indices)
        return torch.cat(out, dim=1)


def gather_neighbours(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``points`` [B, N, D] gathered at ``idx`` [B, N, k] -> [B, N, k, D]."""
    b, n, k = idx.shape
    flat = idx.reshape(b, n * k, 1).expand(-1, -1, points.shape[-1])
    return points.gather(1, flat).reshape(b, n, k, points.shape[-1])
