"""Heavy-tailed emissions: a Student-t mixture per state, trained by EM through the latent
scale weights of its Gaussian scale-mixture form, so that isolated outlying frames (sensor
spikes) get little weight instead of dragging the means and inflating the variances.

A component is ``t_nu(x; mu, Sigma)``: ``x | u ~ N(mu, Sigma / u)`` with ``u ~ Gamma(nu/2,
nu/2)``. Its log-density is

    lgamma((nu + D)/2) - lgamma(nu/2) - D/2 log(nu pi) - 1/2 log|Sigma|
        - (nu + D)/2 log(1 + delta / nu),        delta = (x - mu)^T Sigma^-1 (x - mu).

The E-step gives each frame, beside its component responsibility ``r``, the expected weight
``E[u] = (nu + D) / (nu + delta)`` and ``E[log u] = psi((nu + D)/2) - log((nu + delta)/2)``; the
M-step is the Gaussian one on ``r E[u]``-weighted frames for the means and the
``r E[u]``-weighted scatter divided by ``sum r`` for the scale matrices; the degrees of freedom
(when learned) solve ``1 + log(nu/2) - psi(nu/2) + sum r (E[log u] - E[u]) / sum r = 0``
(McLachlan and Peel's ECM; the complete-data likelihood separates, so EM stays monotone).
``nu -> inf`` is the Gaussian mixture.

Same accumulate-then-update interface as :class:`~hmm2torch.emissions.GaussianMixture`; the
densities are computed in torch (no fused kernel), in float64 statistics.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import torch
from torch import nn

from ..validation import as_tensor, check_finite, check_probabilities
from .base import Emission, EmissionScores
from .gaussian_ops import COVARIANCE_TYPES, DEAD_COMPONENTS, floor_covariances, gmm_from_frames

__all__ = ["StudentTMixture", "build_student_t", "DOF_RANGE"]

DOF_RANGE = (0.5, 1000.0)
"""Bounds of the learned degrees of freedom (below 1 the mean is undefined; above ~100 the
component is a Gaussian for every practical purpose)."""

_CHUNK = 8192  # frames per block of the Mahalanobis distances


class StudentTMixture(Emission):
    """M-component multivariate Student-t mixture per state, full / diagonal / spherical scale.

    Parameters (unconstrained): weight_logits (N, M); means (N, M, D); full:
    ``scale_tril_raw (N, M, D, D)`` (Cholesky factor of the scale matrix, log of its diagonal on
    the diagonal); diag: ``log_var (N, M, D)``; spherical: ``log_var (N, M)``; ``log_dof (N, M)``
    the log degrees of freedom, re-estimated by EM only when ``learn_dof``.
    """

    def __init__(
        self,
        n_states: int,
        n_components: int,
        n_features: int,
        covariance_type: str = "diag",
        dof: float = 4.0,
        learn_dof: bool = True,
        dtype: torch.dtype = torch.float64,
        device: torch.device | str | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        super().__init__()
        for name, v in (("n_states", n_states), ("n_components", n_components), ("n_features", n_features)):
            if not isinstance(v, int) or isinstance(v, bool) or v < 1:
                raise ValueError(f"{name}: expected a positive integer, got {v!r}")
        if covariance_type not in COVARIANCE_TYPES:
            raise ValueError(f"covariance_type: unknown {covariance_type!r} (use one of {COVARIANCE_TYPES})")
        if dtype not in (torch.float32, torch.float64):
            raise ValueError(f"dtype: expected torch.float32 or torch.float64, got {dtype}")
        if isinstance(dof, bool) or not isinstance(dof, (int, float)) or not DOF_RANGE[0] <= float(dof) <= DOF_RANGE[1]:
            raise ValueError(f"dof: expected a number in [{DOF_RANGE[0]}, {DOF_RANGE[1]}], got {dof!r}")
        if not isinstance(learn_dof, bool):
            raise ValueError(f"learn_dof: expected a bool, got {learn_dof!r}")
        self.n_states, self.n_components, self.n_features = n_states, n_components, n_features
        self.covariance_type = covariance_type
        self.learn_dof = learn_dof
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
        self.log_dof = nn.Parameter(torch.full((N, M), math.log(float(dof)), **kw))

    # ------------------------------------------------------------------ construction
    @classmethod
    def from_params(
        cls,
        weights,
        means,
        scales,
        dof,
        covariance_type: str | None = None,
        learn_dof: bool = True,
        dtype: torch.dtype | None = None,
    ) -> "StudentTMixture":
        """weights (N, M); means (N, M, D); scale matrices (N, M, D, D) full, (N, M, D) diagonal
        or (N, M) spherical (inferred from the shape unless given); dof: a number or (N, M)."""
        mu = as_tensor(means, "means")
        w = as_tensor(weights, "weights")
        cov = as_tensor(scales, "scales")
        if mu.dim() != 3:
            raise ValueError(f"means: expected shape (N, M, D), got {tuple(mu.shape)}")
        N, M, D = mu.shape
        if covariance_type is None:
            covariance_type = {4: "full", 3: "diag", 2: "spherical"}.get(cov.dim())
            if covariance_type is None:
                raise ValueError(f"scales: cannot infer the covariance type from shape {tuple(cov.shape)}")
        dtype = dtype or (mu.dtype if mu.dtype in (torch.float32, torch.float64) else torch.float64)
        model = cls(N, M, D, covariance_type, learn_dof=learn_dof, dtype=dtype)
        model.set_params(w, mu, cov, dof)
        return model

    def set_params(self, weights=None, means=None, scales=None, dof=None) -> None:
        """Write probability-space parameters (shapes checked; scale matrices must be PD)."""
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
            if scales is not None:
                cov = as_tensor(scales, "scales").to(device=dev, dtype=torch.float64)
                check_finite(cov, "scales")
                shape = {"full": (N, M, D, D), "diag": (N, M, D), "spherical": (N, M)}[self.covariance_type]
                if tuple(cov.shape) != shape:
                    raise ValueError(f"scales: expected shape {shape}, got {tuple(cov.shape)}")
                if self.covariance_type == "full":
                    chol, info = torch.linalg.cholesky_ex(0.5 * (cov + cov.transpose(-1, -2)))
                    if bool((info != 0).any()):
                        raise ValueError("scales: a scale matrix is not positive definite")
                    raw = torch.tril(chol, -1) + torch.diag_embed(torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)))
                    self.scale_tril_raw.copy_(raw.to(dt))
                else:
                    if bool((cov <= 0).any()):
                        raise ValueError("scales: variances must be > 0")
                    self.log_var.copy_(torch.log(cov).to(dt))
            if dof is not None:
                nu = torch.as_tensor(dof, dtype=torch.float64, device=dev).expand(N, M)
                if not bool(((nu >= DOF_RANGE[0]) & (nu <= DOF_RANGE[1])).all()):
                    raise ValueError(f"dof: expected values in [{DOF_RANGE[0]}, {DOF_RANGE[1]}]")
                self.log_dof.copy_(torch.log(nu).to(dt))

    # ------------------------------------------------------------------ views
    @property
    def dtype(self) -> torch.dtype:
        return self.means.dtype

    @property
    def weights(self) -> torch.Tensor:
        """(N, M) mixture weights."""
        return torch.softmax(self.weight_logits, -1)

    @property
    def dof(self) -> torch.Tensor:
        """(N, M) degrees of freedom."""
        return torch.exp(self.log_dof)

    def scale_tril(self) -> torch.Tensor:
        """(N, M, D, D) Cholesky factor of each scale matrix (full only)."""
        raw = self.scale_tril_raw
        return torch.tril(raw, -1) + torch.diag_embed(torch.exp(torch.diagonal(raw, dim1=-2, dim2=-1)))

    @property
    def covariances(self) -> torch.Tensor:
        """The scale matrices: (N, M, D, D) full, (N, M, D) diagonal or (N, M) spherical (the
        covariance of a component is ``nu / (nu - 2)`` times its scale, for ``nu > 2``)."""
        if self.covariance_type == "full":
            L = self.scale_tril()
            return L @ L.transpose(-1, -2)
        return torch.exp(self.log_var)

    # ------------------------------------------------------------------ densities
    def _mahalanobis(self, flat: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """flat (F, D) -> (delta (F, N, M) the squared Mahalanobis distances, logdet (N, M) of
        the scale matrices)."""
        N, M, D = self.n_states, self.n_components, self.n_features
        mu = self.means.reshape(N * M, D)
        out = []
        if self.covariance_type == "full":
            L = self.scale_tril().reshape(N * M, D, D)
            logdet = 2 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)
            for a in range(0, flat.shape[0], _CHUNK):
                diff = (flat[a : a + _CHUNK, None, :] - mu[None]).transpose(0, 1)  # (K, f, D)
                z = torch.linalg.solve_triangular(L, diff.transpose(1, 2), upper=False)  # (K, D, f)
                out.append((z * z).sum(1).T)
        else:
            log_var = self.log_var.reshape(N * M, -1)
            var = torch.exp(log_var).expand(N * M, D)
            logdet = log_var.sum(-1) if self.covariance_type == "diag" else D * log_var[:, 0]
            for a in range(0, flat.shape[0], _CHUNK):
                diff = flat[a : a + _CHUNK, None, :] - mu[None]
                out.append((diff * diff / var[None]).sum(-1))
        delta = torch.cat(out) if out else flat.new_zeros(0, N * M)
        return delta.reshape(-1, N, M), logdet.reshape(N, M)

    def _component_terms(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """x (..., D) -> (component log-densities with the log weights (F, N, M), delta (F, N, M))."""
        D = self.n_features
        flat = x.reshape(-1, D).to(self.dtype)
        delta, logdet = self._mahalanobis(flat)
        nu = self.dof
        const = torch.lgamma((nu + D) / 2) - torch.lgamma(nu / 2) - 0.5 * D * torch.log(nu * math.pi) - 0.5 * logdet
        comp = torch.log_softmax(self.weight_logits, -1) + const - 0.5 * (nu + D) * torch.log1p(delta / nu)
        return comp, delta

    def component_log_prob(self, x: torch.Tensor) -> torch.Tensor:
        """x (..., D) -> (..., N, M): log c_nm + log t(x; nu_nm, mu_nm, Sigma_nm)."""
        comp, _ = self._component_terms(x)
        return comp.reshape(*x.shape[:-1], self.n_states, self.n_components)

    def score(self, x: torch.Tensor) -> EmissionScores:
        comp = self.component_log_prob(x)
        if self.n_components == 1:
            return EmissionScores(comp.squeeze(-1))
        return EmissionScores(torch.logsumexp(comp, -1), comp)

    def log_prob(self, x: torch.Tensor) -> torch.Tensor:
        """x (..., D) -> (..., N) log b_n(x)."""
        return self.score(x).log_prob

    # ------------------------------------------------------------------ EM hooks
    def init_stats(self) -> dict[str, torch.Tensor]:
        N, M, D = self.n_states, self.n_components, self.n_features
        kw = dict(dtype=torch.float64, device=self.means.device)
        second = (N, M, D, D) if self.covariance_type == "full" else (N, M, D)
        return {
            "occupancy": torch.zeros(N, M, **kw),  # sum r
            "weight": torch.zeros(N, M, **kw),  # sum r E[u]
            "sum_x": torch.zeros(N, M, D, **kw),  # sum r E[u] x
            "sum_xx": torch.zeros(*second, **kw),  # sum r E[u] x x^T (or its diagonal)
            "dof_term": torch.zeros(N, M, **kw),  # sum r (E[log u] - E[u])
        }

    @torch.no_grad()
    def accumulate(
        self,
        stats: dict[str, torch.Tensor],
        frames: torch.Tensor,
        state_weights: torch.Tensor,
        scores: EmissionScores | None = None,
    ) -> None:
        """Add the statistics of ``frames (F, D)`` with state posteriors ``state_weights (F, N)``
        (in place, float64; see :meth:`init_stats`). The latent scale weights need the
        Mahalanobis distances, so the densities are evaluated here (``scores`` is not used)."""
        if frames.dim() != 2 or frames.shape[1] != self.n_features:
            raise ValueError(f"frames: expected shape (F, {self.n_features}), got {tuple(frames.shape)}")
        if tuple(state_weights.shape) != (frames.shape[0], self.n_states):
            raise ValueError(
                f"state_weights: expected shape ({frames.shape[0]}, {self.n_states}), got {tuple(state_weights.shape)}"
            )
        N, M, D = self.n_states, self.n_components, self.n_features
        keep = state_weights.sum(1) > 0
        frames64, gamma = frames[keep].double(), state_weights[keep].double()
        comp, delta = self._component_terms(frames64)
        comp, delta = comp.double(), delta.double()
        resp = torch.softmax(comp, -1) * gamma[:, :, None] if M > 1 else gamma[:, :, None]  # (F, N, M)
        nu = self.dof.detach().double()
        u = (nu + D) / (nu + delta)
        log_u = torch.digamma((nu + D) / 2) - torch.log((nu + delta) / 2)
        ru = (resp * u).reshape(-1, N * M)
        stats["occupancy"] += resp.sum(0)
        stats["weight"] += ru.sum(0).reshape(N, M)
        stats["dof_term"] += (resp * (log_u - u)).sum(0)
        stats["sum_x"] += (ru.T @ frames64).reshape(N, M, D)
        if self.covariance_type == "full":
            for a in range(0, frames64.shape[0], _CHUNK):
                xc, wc = frames64[a : a + _CHUNK], ru[a : a + _CHUNK]
                stats["sum_xx"] += torch.matmul((wc.T[:, :, None] * xc[None]).transpose(1, 2), xc).reshape(N, M, D, D)
        else:
            stats["sum_xx"] += (ru.T @ (frames64 * frames64)).reshape(N, M, D)

    @torch.no_grad()
    def update(
        self,
        stats: dict[str, torch.Tensor],
        *,
        variance_floor: float | torch.Tensor | None = None,
        min_occupancy: float = 0.0,
        min_component_occupancy: float = 0.0,
        dead_components: str = "keep",
        **options: Any,
    ) -> dict[str, torch.Tensor]:
        """M-step (in place). A state with occupancy ``< min_occupancy`` (or zero) keeps its
        parameters; a component with occupancy ``< min_component_occupancy`` (or zero) keeps
        its old parameters and weight (``dead_components="remove"``: weight 0; ``"reseed"`` is
        treated as ``"keep"``); scale matrices are floored at ``variance_floor`` as the Gaussian
        covariances are (``floor_covariances``); the degrees of freedom are re-estimated when
        ``learn_dof``, within :data:`DOF_RANGE`. Other options are accepted and ignored.
        Returns the report keys of ``GaussianMixture.update``."""
        if dead_components not in DEAD_COMPONENTS:
            raise ValueError(f"dead_components: expected one of {DEAD_COMPONENTS}, got {dead_components!r}")
        N, M, D = self.n_states, self.n_components, self.n_features
        old_w, old_mu, old_cov = (
            self.weights.detach().double(),
            self.means.detach().double(),
            self.covariances.detach().double(),
        )
        old_nu = self.dof.detach().double()
        occ = stats["occupancy"]
        state_occ = occ.sum(1)
        state_ok = (state_occ > 0) & (state_occ >= min_occupancy)
        alive = (occ > 0) & (occ >= min_component_occupancy) & (stats["weight"] > 0) & state_ok[:, None]
        occ_div = torch.where(alive, occ, torch.ones_like(occ))
        wt_div = torch.where(alive, stats["weight"], torch.ones_like(occ))
        mu = stats["sum_x"] / wt_div[..., None]
        if self.covariance_type == "full":
            cov = (stats["sum_xx"] - wt_div[..., None, None] * mu[..., :, None] * mu[..., None, :]) / occ_div[
                ..., None, None
            ]
            cov = 0.5 * (cov + cov.transpose(-1, -2))
        else:
            var = ((stats["sum_xx"] - wt_div[..., None] * mu * mu) / occ_div[..., None]).clamp_min(0)
            cov = var if self.covariance_type == "diag" else var.mean(-1)
        mu = torch.where(alive[..., None], mu, old_mu)
        cov = torch.where(alive.reshape((N, M) + (1,) * (cov.dim() - 2)), cov, old_cov)
        zero = occ.new_zeros((), dtype=torch.long)
        report: dict[str, torch.Tensor] = {
            "floored_variances": zero,
            "skipped_components": zero,
            "reseeded_components": zero,
            "removed_components": zero,
        }
        if variance_floor is not None and not (isinstance(variance_floor, (int, float)) and variance_floor <= 0):
            floor = torch.as_tensor(variance_floor, dtype=torch.float64).to(cov.device).expand(D)
            cov, report["floored_variances"] = floor_covariances(cov, floor, self.covariance_type)
        nu = solve_dof(stats["dof_term"] / occ_div, old_nu) if self.learn_dof else old_nu
        nu = torch.where(alive, nu, old_nu)
        state_div = torch.where(state_ok, state_occ, torch.ones_like(state_occ))
        w = torch.where(alive, occ, torch.zeros_like(occ)) / state_div[:, None]
        dead = state_ok[:, None] & ~alive
        if M > 1 and dead_components != "remove":
            w = torch.where(dead, old_w, w)
            report["skipped_components"] = dead.sum()
        elif M > 1:
            report["removed_components"] = dead.sum()
        w = torch.where(state_ok[:, None], w, old_w)
        w = w / w.sum(-1, keepdim=True)
        report["skipped_states"] = ~state_ok
        report["non_finite"] = self._write(w, mu, cov, nu)
        return report

    @torch.no_grad()
    def _write(self, w: torch.Tensor, mu: torch.Tensor, cov: torch.Tensor, nu: torch.Tensor) -> torch.Tensor:
        """Write re-estimated parameters unless one is invalid (then nothing is written);
        returns the number of invalid values."""
        dt = self.means.dtype
        bad = sum((~torch.isfinite(t)).sum() for t in (w, mu, cov, nu))
        if self.covariance_type == "full":
            chol, info = torch.linalg.cholesky_ex(cov)
            bad = bad + (info != 0).sum()
            diag = torch.diagonal(chol, dim1=-2, dim2=-1)
            new_cov = (torch.tril(chol, -1) + torch.diag_embed(torch.log(diag.clamp_min(1e-300)))).to(dt)
            old_cov = self.scale_tril_raw
        else:
            bad = bad + (cov <= 0).sum()
            new_cov, old_cov = torch.log(cov.clamp_min(1e-300)).to(dt), self.log_var
        ok = bad == 0
        self.weight_logits.copy_(torch.where(ok, torch.log(w).clamp(min=-1e30).to(dt), self.weight_logits))
        self.means.copy_(torch.where(ok, mu.to(dt), self.means))
        old_cov.copy_(torch.where(ok, new_cov, old_cov))
        self.log_dof.copy_(torch.where(ok, torch.log(nu).to(dt), self.log_dof))
        return bad

    @torch.no_grad()
    def initialize(
        self,
        frames: torch.Tensor,
        states: torch.Tensor,
        *,
        variance_floor: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
        **options: Any,
    ) -> None:
        """Per state, k-means over its frames gives the components (weights, means, scale
        matrices floored at ``variance_floor (D,)``), as for the Gaussian mixture; the degrees of
        freedom keep their value. A state without frames gets the global mean and variance."""
        N, M, D = self.n_states, self.n_components, self.n_features
        if frames.dim() != 2 or frames.shape[1] != D:
            raise ValueError(f"frames: expected shape (F, {D}), got {tuple(frames.shape)}")
        if tuple(states.shape) != (frames.shape[0],):
            raise ValueError(f"states: expected shape ({frames.shape[0]},), got {tuple(states.shape)}")
        frames = frames.double()
        floor = (
            torch.zeros(D, dtype=torch.float64, device=frames.device)
            if variance_floor is None
            else variance_floor.double().to(frames.device)
        )
        g_mean = frames.mean(0)
        g_var = frames.var(0, unbiased=False) if frames.shape[0] > 1 else torch.ones_like(g_mean)
        parts = [
            gmm_from_frames(frames[states == n], M, self.covariance_type, floor, generator, fallback=(g_mean, g_var))
            for n in range(N)
        ]
        w = torch.stack([p[0] for p in parts])
        self.set_params(
            w / w.sum(-1, keepdim=True), torch.stack([p[1] for p in parts]), torch.stack([p[2] for p in parts])
        )

    # ------------------------------------------------------------------ sampling
    @torch.no_grad()
    def sample(self, states: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Draw one frame per entry of ``states (...)`` -> (..., D) (a Gaussian draw divided by
        the square root of a Gamma(nu/2, nu/2) weight)."""
        flat = states.reshape(-1).cpu()
        if self.n_components > 1:
            comp = torch.multinomial(self.weights.detach().cpu()[flat], 1, generator=generator).squeeze(1)
        else:
            comp = torch.zeros_like(flat)
        seed = int(torch.randint(0, 2**62, (1,), generator=generator))
        nu = self.dof.detach().cpu().double()[flat, comp].numpy()
        u = torch.from_numpy(np.random.default_rng(seed).gamma(nu / 2, 2 / nu))
        mu = self.means.detach().cpu()[flat, comp]
        z = torch.randn(mu.shape, generator=generator, dtype=mu.dtype) / torch.sqrt(u).to(mu.dtype)[:, None]
        if self.covariance_type == "full":
            out = mu + (self.scale_tril().detach().cpu()[flat, comp] @ z[..., None]).squeeze(-1)
        else:
            var = self.covariances.detach().cpu()[flat, comp]
            out = mu + torch.sqrt(var if self.covariance_type == "diag" else var[..., None]) * z
        return out.reshape(*states.shape, self.n_features).to(self.means.device)


def solve_dof(mean_term: torch.Tensor, start: torch.Tensor, n_iter: int = 60) -> torch.Tensor:
    """The degrees of freedom maximising the EM auxiliary function: the root in ``nu`` of
    ``1 + log(nu/2) - psi(nu/2) + mean_term`` (``mean_term = sum r (E[log u] - E[u]) / sum r``,
    at most -1), by bisection on log nu within :data:`DOF_RANGE` (the bound where no root lies
    inside). ``start`` gives shape and device."""
    lo = torch.full_like(start, math.log(DOF_RANGE[0]))
    hi = torch.full_like(start, math.log(DOF_RANGE[1]))

    def f(log_nu: torch.Tensor) -> torch.Tensor:
        half = torch.exp(log_nu) / 2
        return 1 + torch.log(half) - torch.digamma(half) + mean_term

    for _ in range(n_iter):  # f decreases in nu
        mid = (lo + hi) / 2
        pos = f(mid) > 0
        lo = torch.where(pos, mid, lo)
        hi = torch.where(pos, hi, mid)
    return torch.exp((lo + hi) / 2)


def build_student_t(
    n_states: int,
    dim: int,
    n_components: int = 1,
    covariance_type: str = "diag",
    dof: float = 4.0,
    learn_dof: bool = True,
    dtype: str | torch.dtype = "float64",
    seed: int = 0,
) -> StudentTMixture:
    """A Student-t mixture emission (the factory ``conf/emission/robust.yaml`` points at;
    parameters are set by the initialisation later)."""
    dt = getattr(torch, dtype) if isinstance(dtype, str) else dtype
    return StudentTMixture(
        n_states,
        n_components,
        dim,
        covariance_type,
        dof=float(dof),
        learn_dof=bool(learn_dof),
        dtype=dt,
        generator=torch.Generator().manual_seed(seed),
    )
