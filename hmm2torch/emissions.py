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
from .validation import NonFiniteError, as_tensor, check_finite, check_probabilities

COVARIANCE_TYPES = ("full", "diag", "spherical")
_CHUNK_ELEMENTS = 1 << 24   # frames are processed in chunks of at most this many F*N*M*D values
_LANES_MAX_D = 32           # up to this dimension full covariances take the fused kernel (frames
                            # as the SIMD axis, one parallel region); above it chunked BLAS + the
                            # norm kernel
_MATMUL_FRAMES = 2048       # frames per BLAS chunk on the CPU kernel path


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
        """Fused CPU kernels: (F, D) -> (F, N*M) in x's dtype (float64 sums for the diagonal
        and BLAS paths; full covariances up to _LANES_MAX_D dimensions vectorise over frames,
        in x's dtype after centring)."""
        N, M, D = self.n_states, self.n_components, self.n_features
        C = N * M
        dt = flat.numpy().dtype
        const = -0.5 * D * math.log(2 * math.pi)
        # the small parameter transforms in numpy: torch's tril / log_softmax enter a parallel
        # region even for a few values, which costs a scheduler slice on a loaded machine
        logits = self.weight_logits.detach().double().numpy()
        log_w = logits - logits.max(-1, keepdims=True)
        log_w = torch.from_numpy((log_w - np.log(np.exp(log_w).sum(-1, keepdims=True))).reshape(C))
        if self.covariance_type == "full":
            # z = L^-1 (x - c) - L^-1 (mu - c), centred on the mean of the means against
            # cancellation in float32
            raw = self.scale_tril_raw.detach().double().numpy().reshape(C, D, D)
            diag = np.arange(D)
            L = np.tril(raw, -1)
            L[:, diag, diag] = np.exp(raw[:, diag, diag])
            L = torch.from_numpy(L)
            eye = torch.eye(D, dtype=torch.float64).expand_as(L)
            U = torch.linalg.solve_triangular(L, eye, upper=False)
            mu = self.means.double().reshape(C, D)
            center = mu.mean(0)
            Umu = (U @ (mu - center)[..., None]).squeeze(-1)
            logdet = torch.diagonal(self.scale_tril_raw.double(), dim1=-2, dim2=-1).sum(-1).reshape(C)
            offset = (log_w - logdet + const).numpy()
            xc = flat - center.to(flat.dtype)
            if D <= _LANES_MAX_D:    # frames as the SIMD axis, in x's dtype
                out_t = np.empty((C, flat.shape[0]), dtype=dt)
                full = kernels.launch(kernels.gaussian_full_lanes, flat.shape[0] * C * D * D,
                                      flat.shape[0] // 256)
                full(np.ascontiguousarray(xc.T.numpy()),
                                            U.numpy().astype(dt), Umu.numpy().astype(dt),
                                            offset.astype(dt), out_t)
                return torch.from_numpy(out_t).T
            # large D: chunks of frames through BLAS and one reused, cache-resident buffer
            out = np.empty((flat.shape[0], C), dtype=dt)
            Wt = U.reshape(C * D, D).transpose(0, 1).to(flat.dtype).contiguous()
            umu = np.ascontiguousarray(Umu.numpy())
            step = _MATMUL_FRAMES
            buf = torch.empty(min(step, xc.shape[0]), C * D, dtype=flat.dtype)
            quad = kernels.launch(kernels.gaussian_quad, min(step, xc.shape[0]) * C * D, 2)
            for s0 in range(0, xc.shape[0], step):
                n = min(step, xc.shape[0] - s0)
                y = torch.matmul(xc[s0:s0 + n], Wt, out=buf[:n])
                quad(y.numpy(), umu, offset, out[s0:s0 + n])
        else:
            lv = self.log_var.double()
            if self.covariance_type == "spherical":
                logdet = 0.5 * D * lv
                lv = lv[..., None].expand(N, M, D)
            else:
                logdet = 0.5 * lv.sum(-1)
            out = np.empty((flat.shape[0], C), dtype=dt)
            diag = kernels.launch(kernels.gaussian_diag_logprob, flat.shape[0] * C * D,
                                  flat.shape[0])
            diag(
                np.ascontiguousarray(flat.numpy()), np.ascontiguousarray(self.means.double().reshape(C, D).numpy()),
                np.ascontiguousarray(torch.exp(-lv).reshape(C, D).numpy()),
                (log_w - logdet.reshape(C) + const).numpy(), out)
        return torch.from_numpy(out)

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
        dt = flat.dtype                              # evaluated in x's dtype (e.g. float64 for EM)
        means = self.means.to(dt)
        if self.covariance_type == "full":
            L = self.scale_tril().to(dt)                                     # (N, M, D, D)
            eye = torch.eye(D, dtype=L.dtype, device=L.device).expand_as(L)
            U = torch.linalg.solve_triangular(L, eye, upper=False)            # L^{-1}
            Umu = (U @ means[..., None]).squeeze(-1)                         # (N, M, D)
            Wt = U.reshape(N * M * D, D).transpose(0, 1)                     # (D, NMD)
            logdet = torch.diagonal(self.scale_tril_raw.to(dt), dim1=-2, dim2=-1).sum(-1)
            ones = torch.ones(D, 1, dtype=flat.dtype, device=flat.device)
            outs = []
            for s in range(0, F, chunk):
                z = (flat[s:s + chunk] @ Wt).reshape(-1, N * M, D) - Umu.reshape(N * M, D)
                outs.append(-0.5 * ((z * z) @ ones).reshape(-1, N, M))
            quad = torch.cat(outs, 0) if outs else flat.new_zeros(0, N, M)
            comp = quad - logdet + const
        else:
            log_var = self.log_var.to(dt)
            var = torch.exp(log_var)
            if self.covariance_type == "spherical":
                var = var[..., None].expand(N, M, D)
                logdet = 0.5 * D * log_var
            else:
                logdet = 0.5 * log_var.sum(-1)
            inv = 1.0 / var
            outs = []
            for s in range(0, F, chunk):
                d = flat[s:s + chunk, None, None, :] - means
                outs.append(-0.5 * (d * d * inv).sum(-1))
            quad = torch.cat(outs, 0) if outs else flat.new_zeros(0, N, M)
            comp = quad - logdet + const
        comp = comp + self.log_weights.to(dt)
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
    def accumulate(self, stats: dict[str, torch.Tensor], x: torch.Tensor, weights: torch.Tensor,
                   component_log_prob: torch.Tensor | None = None) -> None:
        """Add the statistics of frames ``x (F, D)`` with state posteriors ``weights (F, N)``
        (in place, float64): occupancy (N, M), sum_x (N, M, D), sum_xx (N, M, D, D) full or
        (N, M, D). ``component_log_prob (F, N, M)`` may be passed if already computed."""
        if x.dim() != 2 or x.shape[1] != self.n_features:
            raise ValueError(f"x: expected shape (F, {self.n_features}), got {tuple(x.shape)}")
        if tuple(weights.shape) != (x.shape[0], self.n_states):
            raise ValueError(f"weights: expected shape ({x.shape[0]}, {self.n_states}), got "
                             f"{tuple(weights.shape)}")
        N, M, D = self.n_states, self.n_components, self.n_features
        xd = x.double()
        if M == 1:
            resp = weights.double()[:, :, None]
        else:
            if component_log_prob is None:
                component_log_prob = self.component_log_prob(xd)
            resp = torch.softmax(component_log_prob.double(), -1) * weights.double()[:, :, None]
        wk = resp.reshape(-1, N * M)
        stats["occupancy"] += wk.sum(0).reshape(N, M)
        stats["sum_x"] += (wk.T @ xd).reshape(N, M, D)
        if self.covariance_type == "full":
            stats["sum_xx"] += torch.einsum("fk,fd,fe->kde", wk, xd, xd).reshape(N, M, D, D)
        else:
            stats["sum_xx"] += (wk.T @ (xd * xd)).reshape(N, M, D)

    @torch.no_grad()
    def update(self, stats: dict[str, torch.Tensor], variance_floor: float | torch.Tensor | None = None,
               min_occupancy: float = 0.0, min_component_occupancy: float = 0.0,
               dead_components: str = "reseed", perturb: float = 0.2) -> dict[str, Any]:
        """M-step from accumulated statistics (in place).

        * a state with occupancy ``< min_occupancy`` (or zero) keeps all its parameters;
        * a component with occupancy ``< min_component_occupancy`` (or zero) is dead:
          ``dead_components="keep"`` keeps its old parameters, ``"remove"`` gives it weight 0,
          ``"reseed"`` replaces it by a split of the heaviest component of its state;
        * variances are floored at ``variance_floor`` (a scalar or a (D,) tensor; None or 0
          switches the floor off), see ``floor_covariances``.

        Returns counts: floored_variances, skipped_states (list), skipped_components,
        reseeded_components, removed_components. Raises ``NonFiniteError`` if a re-estimated
        parameter is not finite.
        """
        if dead_components not in ("reseed", "remove", "keep"):
            raise ValueError(f"dead_components: expected 'reseed', 'remove' or 'keep', "
                             f"got {dead_components!r}")
        N, M, D = self.n_states, self.n_components, self.n_features
        ctype = self.covariance_type
        ow, om, oc = (self.weights.detach().double(), self.means.detach().double(),
                      self.covariances.detach().double())
        occ = stats["occupancy"]
        state_occ = occ.sum(1)
        state_ok = (state_occ > 0) & (state_occ >= min_occupancy)
        comp_ok = (occ > 0) & (occ >= min_component_occupancy) & state_ok[:, None]
        safe = torch.where(comp_ok, occ, torch.ones_like(occ))
        mu = stats["sum_x"] / safe[..., None]
        if ctype == "full":
            cov = stats["sum_xx"] / safe[..., None, None] - mu[..., :, None] * mu[..., None, :]
            cov = 0.5 * (cov + cov.transpose(-1, -2))
        else:
            var = (stats["sum_xx"] / safe[..., None] - mu * mu).clamp_min(0)
            cov = var if ctype == "diag" else var.mean(-1)
        mu = torch.where(comp_ok[..., None], mu, om)
        shape = (N, M) + (1,) * (cov.dim() - 2)
        cov = torch.where(comp_ok.reshape(shape), cov, oc)
        report: dict[str, Any] = {"floored_variances": 0, "skipped_components": 0,
                                  "reseeded_components": 0, "removed_components": 0}
        if variance_floor is not None:
            floor = torch.as_tensor(variance_floor, dtype=torch.float64, device=cov.device)
            if bool((floor > 0).any()):
                cov, report["floored_variances"] = floor_covariances(cov, floor.expand(D), ctype)
        st_safe = torch.where(state_ok, state_occ, torch.ones_like(state_occ))
        w = torch.where(comp_ok, occ, torch.zeros_like(occ)) / st_safe[:, None]
        w = torch.where(state_ok[:, None], w, ow)
        report["skipped_states"] = (~state_ok).nonzero().flatten().tolist()
        dead = state_ok[:, None] & ~comp_ok
        if M > 1 and bool(dead.any()):
            if dead_components == "keep":
                w = torch.where(dead, ow, w)
                w = w / w.sum(1, keepdim=True)
                report["skipped_components"] = int(dead.sum())
            elif dead_components == "remove":
                report["removed_components"] = int(dead.sum())
            else:
                for n, m in dead.nonzero().tolist():
                    j = int(torch.where(dead[n], torch.full_like(w[n], -1.0), w[n]).argmax())
                    if w[n, j] <= 0:
                        continue
                    sd = std_of(cov[n, j], ctype, D)
                    m0 = mu[n, j].clone()
                    mu[n, j] = m0 - perturb * sd
                    mu[n, m] = m0 + perturb * sd
                    cov[n, m] = cov[n, j]
                    w[n, j] = w[n, j] / 2
                    w[n, m] = w[n, j]
                    report["reseeded_components"] += 1
        for name, v in (("weights", w), ("means", mu), ("covariances", cov)):
            if not bool(torch.isfinite(v).all()):
                raise NonFiniteError(f"re-estimated {name} became non-finite "
                                     f"({int((~torch.isfinite(v)).sum())} value(s)); raise "
                                     "variance_floor or min_occupancy")
        self.set_params(w / w.sum(-1, keepdim=True), mu, cov)
        return report

    # ------------------------------------------------------------------ sampling
    @torch.no_grad()
    def sample(self, states: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Draw one frame per entry of ``states (...)`` -> (..., D)."""
        flat = states.reshape(-1)
        if self.n_components > 1:   # drawn on the CPU, where the generator lives
            w = self.weights.detach().cpu()[flat.cpu()]
            comp = torch.multinomial(w, 1, generator=generator).squeeze(1).to(flat.device)
        else:
            comp = torch.zeros_like(flat)
        mu = self.means[flat, comp]
        z = torch.randn(mu.shape, generator=generator, dtype=mu.dtype).to(mu.device)
        if self.covariance_type == "full":
            out = mu + (self.scale_tril()[flat, comp] @ z[..., None]).squeeze(-1)
        else:
            var = self.covariances[flat, comp]
            sd = torch.sqrt(var if self.covariance_type == "diag" else var[..., None])
            out = mu + sd * z
        return out.reshape(*states.shape, self.n_features)


def floor_covariances(cov: torch.Tensor, floor: torch.Tensor, covariance_type: str
                      ) -> tuple[torch.Tensor, int]:
    """Apply a per-dimension variance floor ``floor (D,)``; return (floored covariances,
    number of floored values).

    full: eigenvalues of the floor-whitened covariance D^-1/2 S D^-1/2 are clamped at 1, the
    maximiser of the Gaussian auxiliary function under S >= D, so EM stays monotone.
    diag: elementwise max. spherical: the single variance is floored at the mean floor.
    """
    floor = floor.to(cov)
    if covariance_type == "full":
        s = floor.clamp_min(1e-300).sqrt()
        w = cov / (s[:, None] * s[None, :])
        w = 0.5 * (w + w.transpose(-1, -2))
        evals, evecs = torch.linalg.eigh(w)
        need = (evals < 1.0).any(-1)
        n = int((evals < 1.0).sum())
        if n == 0:
            return cov, 0
        w = (evecs * evals.clamp_min(1.0)[..., None, :]) @ evecs.transpose(-1, -2)
        out = w * (s[:, None] * s[None, :])
        # un-floored matrices stay bit-identical
        return torch.where(need[..., None, None], 0.5 * (out + out.transpose(-1, -2)), cov), n
    if covariance_type == "diag":
        return torch.maximum(cov, floor.expand_as(cov)), int((cov < floor).sum())
    if covariance_type == "spherical":
        f = floor.mean()
        return cov.clamp_min(f), int((cov < f).sum())
    raise ValueError(f"covariance_type: unknown {covariance_type!r}")


def std_of(cov: torch.Tensor, covariance_type: str, n_features: int) -> torch.Tensor:
    """Per-dimension standard deviations (..., D) of covariances of any type."""
    if covariance_type == "full":
        return torch.diagonal(cov, dim1=-2, dim2=-1).clamp_min(0).sqrt()
    if covariance_type == "diag":
        return cov.clamp_min(0).sqrt()
    return cov.clamp_min(0).sqrt()[..., None].expand(*cov.shape, n_features)
