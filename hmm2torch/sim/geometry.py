"""Vectorised 2-D ray casting against line segments and circles (numpy)."""

from __future__ import annotations

from typing import NamedTuple

import numpy as np


class Hits(NamedTuple):
    """Per ray: dist (...,) (inf = no hit), seg (...,) segment index (-1 none), u (...,) position along the
    segment in [0, 1], cos_inc (...,) |cos| of the angle between ray and surface normal, seg_len (...,)."""

    dist: np.ndarray
    seg: np.ndarray
    u: np.ndarray
    cos_inc: np.ndarray
    seg_len: np.ndarray


def cast_segments(origins: np.ndarray, dirs: np.ndarray, segs: np.ndarray, chunk: int = 8192) -> Hits:
    """First hit of rays ``origins (..., 2) + t * dirs (..., 2)`` (unit dirs) on ``segs (S, 4)``
    given as (x0, y0, x1, y1). Returns :class:`Hits` with the leading shape of ``origins``."""
    shape = origins.shape[:-1]
    o = origins.reshape(-1, 2)
    d = dirs.reshape(-1, 2)
    n = o.shape[0]
    dist = np.full(n, np.inf)
    seg_idx = np.full(n, -1, dtype=np.int64)
    u_out = np.zeros(n)
    if len(segs) == 0 or n == 0:
        return Hits(
            dist.reshape(shape),
            seg_idx.reshape(shape),
            u_out.reshape(shape),
            u_out.reshape(shape),
            u_out.reshape(shape),
        )
    a = segs[:, :2]
    r = segs[:, 2:] - a  # (S, 2)
    for lo in range(0, n, chunk):
        oo, dd = o[lo : lo + chunk, None, :], d[lo : lo + chunk, None, :]
        denom = dd[..., 0] * r[:, 1] - dd[..., 1] * r[:, 0]  # cross(d, r)
        ao = a[None] - oo
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (ao[..., 0] * r[:, 1] - ao[..., 1] * r[:, 0]) / denom
            u = (ao[..., 0] * dd[..., 1] - ao[..., 1] * dd[..., 0]) / denom
        ok = (np.abs(denom) > 1e-12) & (t > 1e-9) & (u >= 0.0) & (u <= 1.0)
        t = np.where(ok, t, np.inf)
        best = np.argmin(t, axis=1)
        rows = np.arange(len(best))
        dist[lo : lo + chunk] = t[rows, best]
        seg_idx[lo : lo + chunk] = np.where(np.isfinite(t[rows, best]), best, -1)
        u_out[lo : lo + chunk] = np.where(np.isfinite(t[rows, best]), u[rows, best], 0.0)
    seg_len = np.linalg.norm(r, axis=1)
    safe = np.maximum(seg_idx, 0)
    normal = np.stack([-r[:, 1], r[:, 0]], axis=1) / np.maximum(seg_len, 1e-12)[:, None]
    cos_inc = np.abs(np.einsum("ij,ij->i", d, normal[safe]))
    return Hits(
        dist.reshape(shape),
        seg_idx.reshape(shape),
        u_out.reshape(shape),
        np.where(seg_idx >= 0, cos_inc, 0.0).reshape(shape),
        seg_len[safe].reshape(shape),
    )


def cast_circles(origins: np.ndarray, dirs: np.ndarray, circles: np.ndarray) -> np.ndarray:
    """Distance to the first circle hit: origins/dirs (T, R, 2), circles (T, P, 3) as (cx, cy, radius)
    (radius 0 = absent). Returns (T, R), inf where nothing is hit."""
    if circles.shape[1] == 0:
        return np.full(origins.shape[:-1], np.inf)
    c = circles[:, None, :, :2] - origins[:, :, None, :]  # (T, R, P, 2)
    proj = np.einsum("trpk,trk->trp", c, dirs)
    perp2 = np.einsum("trpk,trpk->trp", c, c) - proj**2
    rad2 = circles[:, None, :, 2] ** 2
    with np.errstate(invalid="ignore"):
        t = proj - np.sqrt(rad2 - perp2)
    ok = (rad2 > perp2) & (t > 1e-9) & (circles[:, None, :, 2] > 0)
    return np.where(ok, t, np.inf).min(axis=2)


def reflect(dirs: np.ndarray, segs: np.ndarray, seg_idx: np.ndarray) -> np.ndarray:
    """Mirror unit directions (..., 2) about the segments ``seg_idx`` (specular bounce)."""
    r = segs[np.maximum(seg_idx, 0), 2:] - segs[np.maximum(seg_idx, 0), :2]
    r = r / np.maximum(np.linalg.norm(r, axis=-1, keepdims=True), 1e-12)
    along = np.sum(dirs * r, axis=-1, keepdims=True)
    return 2 * along * r - dirs
