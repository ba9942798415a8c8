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
    with torch.no_grad():
        sq = (points * points).sum(-1)  # [B, N]
        per_row = max(1, b * n * points.element_size())
        chunk = max(1, min(n, max_chunk_bytes // per_row))
        out = []
        for start in range(0, n, chunk):
            q = points[:, start : start + chunk]
            # squared distances ||q||^2 + ||p||^2 - 2 q.p, shape [B, chunk, N]
            d = torch.baddbmm(sq[:, None, :], q, points.transpose(1, 2), alpha=-2.0)
            d += sq[:, start : start + chunk, None]
            # make the query itself come first even when rounding gives it a tiny non-zero distance
            rows = torch.arange(q.shape[1], device=points.device)
            d[:, rows, start + rows] = -1.0
            out.append(d.topk(k, dim=-1, largest=False, sorted=True).indices)
        return torch.cat(out, dim=1)


def gather_neighbours(points: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """``points`` [B, N, D] gathered at ``idx`` [B, N, k] -> [B, N, k, D]."""
    b, n, k = idx.shape
    flat = idx.reshape(b, n * k, 1).expand(-1, -1, points.shape[-1])
    return points.gather(1, flat).reshape(b, n, k, points.shape[-1])
