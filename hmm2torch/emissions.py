"""Emission models: per-state observation densities behind one interface.

``Emission.log_prob(x (B, T, D)) -> (B, T, N)``, plus the EM hooks used by training:
``init_stats()`` (zero sufficient statistics), ``accumulate(stats, x (F, D), weights (F, N))``
(posterior-weighted statistics, summed over any number of calls) and ``update(stats, ...)``
(the M-step). Statistics are float64 whatever the model's dtype.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import nn

from . import kernels
from .validation import as_tensor, check_finite, check_probabilities

COVARIANCE_TYPES = ("full", "diag", "spherical")
_CHUNK_ELEMENTS = 1 << 24   # frames are processed in chunks of at most this many F*N*M*D values


class Emission(nn.Module):
    """Interface of a per-state emission density."""

    n_states: int
    n_features: int

    def log_prob(self, x: torch.Tensor) -> torch.Tensor:  # (..., D) -> (..., N)
        raise NotImplementedError

    def init_stats(self) -> dict[str, torch.Tensor]:
        raise NotImplementedError

    def accumulate(self, stats: dict[str, torch.Tensor], x: torch.Tensor,
                   weights: torch.Tensor) -> None:
        raise NotImplementedError

    def update(self, stats: dict[str, torch.Tensor], **options: Any) -> dict[str, Any]:
        raise NotImplementedError

    def sample(self, states: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        raise NotImplementedError


class GaussianMixture(Emission):
    """M-component Gaussian mixture per state, full / diagonal / spherical covariance.

    Parameters (unconstrained, usable by gradient training):
      weight_logits (N, M); means (N, M, D);
      full: ``scale_tril_raw (N, M, D, D)`` lower triangle of the covariance Cholesky factor with
      the log of its diagonal on the diagonal; diag: ``log_var (N, M, D)``; spherical:
      ``log_var (N, M)``.
    """

    def __init__(self, n_states: int, n_components: int, n_features: int,
                 covariance_type: str = "full", dtype: torch.dtype = torch.float32,
                 device: torch.device | str | None = None,
                 generator: torch.Generator | None = None) -> None:
        super().__init__()
        for name, v in (("n_states", n_states), ("n_components", n_components),
                        ("n_features", n_features)):
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name}: expected a positive integer, got {v!r}")
        if covariance_type not in COVARIANCE_TYPES:
            raise ValueError(f"covariance_type: unknown {covariance_type!r} "
                             f"(use one of {COVARIANCE_TYPES})")
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype: expected torch.float32 or torch.float64, got {dtype}")
        self.n_states, self.n_components, self.n_features = n_states, n_components, n_features
        self.covariance_type = covariance_type
        N, M, D = n_states, n_components, n_features
        kw = dict(dtype=dtype, device=device)
        self.weight_logits = nn.Parameter(torch.zeros(N, M, **kw))
        self.means = nn.Parameter(torch.randn(N, M, D, generator=generator, dtype=dtype).to(device))
        if covariance_type == "full":
            self.scale_tril_raw = nn.Parameter(torch.zeros(N, M, D, D, **kw))
        elif covariance_type == "diag":
            self.log_var = nn.Parameter(torch.zeros(N, M, D, **kw))
        else:
            self.log_var = nn.Parameter(torch.zeros(N, M, **kw))

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_params(cls, weights, means, covariances, covariance_type: str | None = None,
                    dtype: torch.dtype | None = None, device=None) -> "GaussianMixture":
        """weights (N, M); means (N, M, D); covariances (N, M, D, D) full, (N, M, D) diagonal
        or (N, M) spherical (inferred from the shape unless ``covariance_type`` is given)."""
        w = as_tensor(weights, "weights")
        mu = as_tensor(means, "means")
        cov = as_tensor(covariances, "covariances")
        if dtype is None:
            dtype = mu.dtype if mu.dtype in (torch.float32, torch.float64) else torch.float32
        if w.dim() != 2:
            raise ValueError(f"weights: expected shape (N, M), got {tuple(w.shape)}")
        N, M = w.shape
        if mu.dim() != 3 or tuple(mu.shape[:2]) != (N, M):
            raise ValueError(f"means: expected shape ({N}, {M}, D), got {tuple(mu.shape)}")
        D = mu.shape[2]
        if covariance_type is None:
            covariance_type = {4: "full", 3: "diag", 2: "spherical"}.get(cov.dim(), "?")
        expected = {"full": (N, M, D, D), "diag": (N, M, D), "spherical": (N, M)}
        if covariance_type not in expected:
            raise ValueError(f"covariances: cannot infer the covariance type from shape "
                             f"{tuple(cov.shape)}")
        if tuple(cov.shape) != expected[covariance_type]:
            raise ValueError(f"covariances: expected shape {expected[covariance_type]} for "
                             f"'{covariance_type}', got {tuple(cov.shape)}")
        check_probabilities(w.double(), "weights")
        check_finite(mu, "means")
        check_finite(cov, "covariances")
        model = cls(N, M, D, covariance_type, dtype=dtype, device=device)
        model.set_params(w, mu, cov)
        return model

    def set_params(self, weights=None, means=None, covariances=None) -> None:
        """Write probability-space parameters (validated shapes; covariances must be PD)."""
        N, M, D = self.n_states, self.n_components, self.n_features
        dev, dt = self.means.device, self.means.dtype
        with torch.no_grad():
            if weights is not None:
                w = as_tensor(weights, "weights").to(device=dev, dtype=torch.float64)
                if tuple(w.shape) != (N, M):
                    raise ValueError(f"weights: expected shape {(N, M)}, got {tuple(w.shape)}")
                check_probabilities(w, "weights")
                self.weight_logits.copy_(torch.log(w).clamp(min=-1e30).to(dt))
            if means is not None:
                mu = as_tensor(means, "means").to(device=dev, dtype=dt)
                if tuple(mu.shape) != (N, M, D):
                    raise ValueError(f"means: expected shape {(N, M, D)}, got {tuple(mu.shape)}")
                check_finite(mu, "means")
                self.means.copy_(mu)
            if covariances is not None:
                cov = as_tensor(covariances, "covariances").to(device=dev, dtype=torch.float64)
                check_finite(cov, "covariances")
                if self.covariance_type == "full":
                    if tuple(cov.shape) != (N, M, D, D):
                        raise ValueError(f"covariances: expected shape {(N, M, D, D)}, got "
                                         f"{tuple(cov.shape)}")
                    if not torch.allclose(cov, cov.transpose(-1, -2), atol=1e-6, rtol=1e-5):
                        raise ValueError("covariances: matrices must be symmetric")
                    chol, info = torch.linalg.cholesky_ex(cov)
                    if bool((info != 0).any()):
                        bad = (info != 0).nonzero()[0].tolist()
                        raise ValueError(f"covariances: matrix {tuple(bad)} is not positive "
                                         f"definite")
                    raw = torch.tril(chol, -1) + torch.diag_embed(
                        torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)))
                    self.scale_tril_raw.copy_(raw.to(dt))
                else:
                    shape = (N, M, D) if self.covariance_type == "diag" else (N, M)
                    if tuple(cov.shape) != shape:
                        raise ValueError(f"covariances: expected shape {shape}, got "
                                         f"{tuple(cov.shape)}")
                    if bool((cov <= 0).any()):
                        raise ValueError("covariances: variances must be > 0")
                    self.log_var.copy_(torch.log(cov).to(dt))

    # ------------------------------------------------------------------ views
    @property
    def dtype(self) -> torch.dtype:
        return self.means.dtype

    @property
    def weights(self) -> torch.Tensor:
        """(N, M) mixture weights."""
        return torch.softmax(self.weight_logits, -1)

    @property
    def log_weights(self) -> torch.Tensor:
        return torch.log_softmax(self.weight_logits, -1)

    def scale_tril(self) -> torch.Tensor:
        """(N, M, D, D) Cholesky factor of each covariance (full covariance only)."""
        raw = self.scale_tril_raw
        return torch.tril(raw, -1) + torch.diag_embed(torch.exp(torch.diagonal(raw, dim1=-2, dim2=-1)))

    @property
    def covariances(self) -> torch.Tensor:
        """(N, M, D, D) full, (N, M, D) diagonal or (N, M) spherical covariances."""
        if self.covariance_type == "full":
            L = self.scale_tril()
            return L @ L.transpose(-1, -2)
        return torch.exp(self.log_var)

    # ------------------------------------------------------------------ densities
    def _use_kernel(self, x: torch.Tensor) -> bool:
        if not kernels.HAVE_NUMBA or x.device.type != "cpu":
            return False
        return not (torch.is_grad_enabled() and (x.requires_grad or any(
            p.requires_grad for p in self.parameters())))

    @torch.no_grad()
    def _component_log_prob_kernel(self, flat: torch.Tensor) -> torch.Tensor:
        """Fused CPU kernel (float64 inside): (F, D) -> (F, N*M)."""
        N, M, D = self.n_states, self.n_components, self.n_features
        C = N * M
        xd = np.ascontiguousarray(flat.double().numpy())
        out = np.empty((flat.shape[0], C))
        const = -0.5 * D * math.log(2 * math.pi)
        log_w = self.log_weights.double().reshape(C)
        if self.covariance_type == "full":
            L = self.scale_tril().double().reshape(C, D, D)
            eye = torch.eye(D, dtype=torch.float64).expand_as(L)
            U = torch.linalg.solve_triangular(L, eye, upper=False)
            Umu = (U @ self.means.double().reshape(C, D, 1)).squeeze(-1)
            logdet = torch.diagonal(self.scale_tril_raw.double(), dim1=-2, dim2=-1).sum(-1).reshape(C)
            kernels.gaussian_full_logprob(xd, U.numpy(), Umu.numpy(),
                                          (log_w - logdet + const).numpy(), out)
        else:
            lv = self.log_var.double()
            if self.covariance_type == "spherical":
                logdet = 0.5 * D * lv
                lv = lv[..., None].expand(N, M, D)
            else:
                logdet = 0.5 * lv.sum(-1)
            kernels.gaussian_diag_logprob(
                xd, np.ascontiguousarray(self.means.double().reshape(C, D).numpy()),
                np.ascontiguousarray(torch.exp(-lv).reshape(C, D).numpy()),
                (log_w - logdet.reshape(C) + const).numpy(), out)
        return torch.from_numpy(out).to(flat.dtype)

    def component_log_prob(self, x: torch.Tensor) -> torch.Tensor:
        """x (..., D) -> (..., N, M): log c_nm + log N(x; mu_nm, Sigma_nm)."""
        N, M, D = self.n_states, self.n_components, self.n_features
        lead = x.shape[:-1]
        flat = x.reshape(-1, D)
        if self._use_kernel(x):
            return self._component_log_prob_kernel(flat).reshape(*lead, N, M)
        F = flat.shape[0]
        chunk = max(1, _CHUNK_ELEMENTS // max(1, N * M * D))
        const = -0.5 * D * math.log(2 * math.pi)
        if self.covariance_type == "full":
            L = self.scale_tril()                                            # (N, M, D, D)
            eye = torch.eye(D, dtype=L.dtype, device=L.device).expand_as(L)
            U = torch.linalg.solve_triangular(L, eye, upper=False)            # L^{-1}
            Umu = (U @ self.means[..., None]).squeeze(-1)                    # (N, M, D)
            Wt = U.reshape(N * M * D, D).transpose(0, 1)                     # (D, NMD)
            logdet = torch.diagonal(self.scale_tril_raw, dim1=-2, dim2=-1).sum(-1)  # log|L|
            ones = torch.ones(D, 1, dtype=flat.dtype, device=flat.device)
            outs = []
            for s in range(0, F, chunk):
                z = (flat[s:s + chunk] @ Wt).reshape(-1, N * M, D) - Umu.reshape(N * M, D)
                outs.append(-0.5 * ((z * z) @ ones).reshape(-1, N, M))
            quad = torch.cat(outs, 0) if outs else flat.new_zeros(0, N, M)
            comp = quad - logdet + const
        else:
            var = torch.exp(self.log_var)
            if self.covariance_type == "spherical":
                var = var[..., None].expand(N, M, D)
                logdet = 0.5 * D * self.log_var
            else:
                logdet = 0.5 * self.log_var.sum(-1)
            inv = 1.0 / var
            outs = []
            for s in range(0, F, chunk):
                d = flat[s:s + chunk, None, None, :] - self.means
                outs.append(-0.5 * (d * d * inv).sum(-1))
            quad = torch.cat(outs, 0) if outs else flat.new_zeros(0, N, M)
            comp = quad - logdet + const
        comp = comp + self.log_weights
        return comp.reshape(*lead, N, M)

    def log_prob(self, x: torch.Tensor) -> torch.Tensor:
        """x (..., D) -> (..., N) log b_n(x)."""
        comp = self.component_log_prob(x)
        if self.n_components == 1:
            return comp.squeeze(-1)
        return torch.logsumexp(comp, -1)

    # ------------------------------------------------------------------ EM hooks
    def init_stats(self) -> dict[str, torch.Tensor]:
        N, M, D = self.n_states, self.n_components, self.n_features
        kw = dict(dtype=torch.float64, device=self.means.device)
        second = (N, M, D, D) if self.covariance_type == "full" else (N, M, D)
        return {"occupancy": torch.zeros(N, M, **kw), "sum_x": torch.zeros(N, M, D, **kw),
                "sum_xx": torch.zeros(*second, **kw)}

    @torch.no_grad()
    def accumulate(self, stats: dict[str, torch.Tensor], x: torch.Tensor,
                   weights: torch.Tensor) -> None:
        """Add the statistics of frames ``x (F, D)`` with state posteriors ``weights (F, N)``."""
        if x.dim() != 2 or x.shape[1] != self.n_features:
            raise ValueError(f"x: expected shape (F, {self.n_features}), got {tuple(x.shape)}")
        if weights.shape != (x.shape[0], self.n_states):
            raise ValueError(f"weights: expected shape ({x.shape[0]}, {self.n_states}), got "
                             f"{tuple(weights.shape)}")
        if self.n_components == 1:
            resp = weights.double()[:, :, None]
        else:
            resp = torch.softmax(self.component_log_prob(x).double(), -1) * weights.double()[:, :, None]
        xd = x.double()
        stats["occupancy"] += resp.sum(0)
        stats["sum_x"] += torch.einsum("fnm,fd->nmd", resp, xd)
        if self.covariance_type == "full":
            stats["sum_xx"] += torch.einsum("fnm,fd,fe->nmde", resp, xd, xd)
        else:
            stats["sum_xx"] += torch.einsum("fnm,fd->nmd", resp, xd * xd)

    @torch.no_grad()
    def update(self, stats: dict[str, torch.Tensor], variance_floor: float | torch.Tensor = 0.0,
               min_occupancy: float = 1e-3) -> dict[str, Any]:
        """M-step from accumulated statistics. Components whose occupancy is below
        ``min_occupancy`` keep their parameters; variances are floored at ``variance_floor``
        (a scalar or a (D,) tensor; 0 switches the floor off). Returns counts of what was
        floored and what was not updated."""
        occ = stats["occupancy"]
        N, M, D = self.n_states, self.n_components, self.n_features
        updated = occ > min_occupancy                                         # (N, M)
        safe = torch.where(updated, occ, torch.ones_like(occ))
        mu = stats["sum_x"] / safe[..., None]
        floor = torch.as_tensor(variance_floor, dtype=torch.float64, device=occ.device)
        floor = floor.expand(D) if floor.dim() == 0 else floor
        old_mu = self.means.double()
        old_cov = self.covariances.double()
        if self.covariance_type == "full":
            cov = stats["sum_xx"] / safe[..., None, None] - mu[..., :, None] * mu[..., None, :]
            cov = 0.5 * (cov + cov.transpose(-1, -2))
            diag = torch.diagonal(cov, dim1=-2, dim2=-1)
            floored = diag < floor
            cov = cov + torch.diag_embed(torch.clamp(floor - diag, min=0))
            cov = torch.where(updated[..., None, None], cov, old_cov)
            # keep the matrices positive definite (a zero floor with degenerate data)
            eye = torch.eye(D, dtype=cov.dtype, device=cov.device)
            for _ in range(8):
                info = torch.linalg.cholesky_ex(cov).info
                if not bool((info != 0).any()):
                    break
                jitter = 1e-6 * torch.diagonal(cov, dim1=-2, dim2=-1).abs().mean(-1).clamp(min=1e-12)
                cov = cov + ((info != 0).to(cov.dtype) * jitter)[..., None, None] * eye
        else:
            var = stats["sum_xx"] / safe[..., None] - mu * mu
            if self.covariance_type == "spherical":
                var = var.mean(-1)
                f = floor.mean()
                floored = (var < f)[..., None]
                var = torch.clamp(var, min=max(float(f), 1e-12))
                cov = torch.where(updated, var, old_cov)
            else:
                floored = var < floor
                var = torch.maximum(var, floor.clamp(min=1e-12))
                cov = torch.where(updated[..., None], var, old_cov)
        mu = torch.where(updated[..., None], mu, old_mu)
        state_occ = occ.sum(-1, keepdim=True)
        new_w = torch.where(state_occ > min_occupancy, occ / state_occ.clamp(min=1e-300),
                            self.weights.double())
        new_w = new_w / new_w.sum(-1, keepdim=True)
        self.set_params(new_w, mu, cov)
        return {"n_floored": int((floored & updated[..., None]).sum()),
                "n_not_updated": int((~updated).sum())}

    # ------------------------------------------------------------------ sampling
    @torch.no_grad()
    def sample(self, states: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Draw one frame per entry of ``states (...)`` -> (..., D)."""
        flat = states.reshape(-1)
        w = self.weights[flat]
        comp = torch.multinomial(w, 1, generator=generator).squeeze(1) if self.n_components > 1 \
            else torch.zeros_like(flat)
        mu = self.means[flat, comp]
        z = torch.randn(mu.shape, generator=generator, dtype=mu.dtype).to(mu.device)
        if self.covariance_type == "full":
            out = mu + (self.scale_tril()[flat, comp] @ z[..., None]).squeeze(-1)
        else:
            var = self.covariances[flat, comp]
            sd = torch.sqrt(var if self.covariance_type == "diag" else var[..., None])
            out = mu + sd * z
        return out.reshape(*states.shape, self.n_features)
