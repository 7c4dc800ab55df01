"""Emission models: per-state observation densities behind one interface.

``Emission`` is everything training needs of an observation model: densities
(``log_prob``), EM statistics in the accumulate-then-update style (``init_stats``,
``accumulate(stats, frames, state_weights)``, ``update(stats, ...)``), initialisation from
frames with a state assignment (``initialize``) and optional growth (``split``). Training code
touches an emission only through these methods, so any family trains through the same EM code.
Statistics are float64 on the emission's device whatever the model's dtype.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import nn

from . import emission_grad, kernels
from .constants import LOG_2PI
from .validation import as_tensor, check_finite, check_probabilities

COVARIANCE_TYPES = ("full", "diag", "spherical")
DEAD_COMPONENTS = ("reseed", "remove", "keep")
_CHUNK_ELEMENTS = 1 << 24  # frames are processed in chunks of at most this many F*N*M*D values
_LANES_MAX_D = 32  # up to this dimension full covariances take the fused kernel (frames
# as the SIMD axis, one parallel region); above it chunked BLAS + the
# norm kernel
_MATMUL_FRAMES = 2048  # frames per BLAS chunk on the CPU kernel path


class Emission(nn.Module):
    """Interface of a per-state emission density (``N`` states, ``D`` features).

    ``update`` returns a report of tensors (counts, masks) so that an M-step on a GPU needs no
    host synchronisation; keys a family does not use may be left out. Families that EM does not
    re-estimate (e.g. a network trained by gradient) return ``{}`` from ``init_stats`` and
    ``update`` and ignore ``accumulate``.
    """

    n_states: int
    n_features: int

    def log_prob(self, x: torch.Tensor) -> torch.Tensor:
        """x (..., D) -> (..., N) log b_n(x)."""
        raise NotImplementedError

    def init_stats(self) -> dict[str, torch.Tensor]:
        """Zero sufficient statistics (float64, on the emission's device)."""
        raise NotImplementedError

    def accumulate(self, stats: dict[str, torch.Tensor], frames: torch.Tensor, state_weights: torch.Tensor) -> None:
        """Add the statistics of ``frames (F, D)`` with state posteriors ``state_weights (F, N)``
        to ``stats`` in place (any latent structure inside a state is the emission's own)."""
        raise NotImplementedError

    def update(
        self,
        stats: dict[str, torch.Tensor],
        *,
        variance_floor: float | torch.Tensor | None = None,
        min_occupancy: float = 0.0,
        min_component_occupancy: float = 0.0,
        dead_components: str = "reseed",
        perturb: float = 0.2,
    ) -> dict[str, torch.Tensor]:
        """M-step from accumulated statistics (in place); returns a report of tensors."""
        raise NotImplementedError

    def initialize(
        self,
        frames: torch.Tensor,
        states: torch.Tensor,
        *,
        variance_floor: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        """Set the parameters from ``frames (F, D)`` assigned to ``states (F,)`` (long)."""
        raise NotImplementedError

    def split(self, n_components: int, perturb: float = 0.2) -> "Emission":
        """A grown copy with ``n_components`` per state (mixture splitting); families without
        components raise ``NotImplementedError``."""
        raise NotImplementedError(f"{type(self).__name__} has no components to split")

    def sample(self, states: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """One frame per entry of ``states (...)`` -> (..., D)."""
        raise NotImplementedError


class FixedEmission(Emission):
    """Base of the families EM does not re-estimate (a network trained by gradient, a frozen
    classifier, views of a shared one): no statistics, no M-step, nothing to initialise, so EM
    with such an emission re-estimates the transitions and exits only."""

    def init_stats(self) -> dict[str, torch.Tensor]:
        return {}

    def accumulate(self, stats: dict[str, torch.Tensor], frames: torch.Tensor, state_weights: torch.Tensor) -> None:
        """Nothing to accumulate."""

    def update(self, stats: dict[str, torch.Tensor], **options: Any) -> dict[str, torch.Tensor]:
        return {}

    def initialize(
        self,
        frames: torch.Tensor,
        states: torch.Tensor,
        *,
        variance_floor: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        """Nothing to initialise (set up by its own training)."""


class GaussianMixture(Emission):
    """M-component Gaussian mixture per state, full / diagonal / spherical covariance.

    Parameters (unconstrained, usable by gradient training):
      weight_logits (N, M); means (N, M, D);
      full: ``scale_tril_raw (N, M, D, D)`` lower triangle of the covariance Cholesky factor with
      the log of its diagonal on the diagonal; diag: ``log_var (N, M, D)``; spherical:
      ``log_var (N, M)``.
    """

    def __init__(
        self,
        n_states: int,
        n_components: int,
        n_features: int,
        covariance_type: str = "full",
        dtype: torch.dtype = torch.float32,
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
    def from_params(
        cls,
        weights,
        means,
        covariances,
        covariance_type: str | None = None,
        dtype: torch.dtype | None = None,
        device=None,
    ) -> "GaussianMixture":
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
            if covariance_type != "?":
                raise ValueError(f"covariance_type: unknown {covariance_type!r} (use one of {COVARIANCE_TYPES})")
            raise ValueError(f"covariances: cannot infer the covariance type from shape {tuple(cov.shape)}")
        if tuple(cov.shape) != expected[covariance_type]:
            raise ValueError(
                f"covariances: expected shape {expected[covariance_type]} for "
                f"'{covariance_type}', got {tuple(cov.shape)}"
            )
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
                        raise ValueError(f"covariances: expected shape {(N, M, D, D)}, got {tuple(cov.shape)}")
                    if not torch.allclose(cov, cov.transpose(-1, -2), atol=1e-6, rtol=1e-5):
                        raise ValueError("covariances: matrices must be symmetric")
                    chol, info = torch.linalg.cholesky_ex(cov)
                    if bool((info != 0).any()):
                        bad = (info != 0).nonzero()[0].tolist()
                        raise ValueError(f"covariances: matrix {tuple(bad)} is not positive definite")
                    raw = torch.tril(chol, -1) + torch.diag_embed(torch.log(torch.diagonal(chol, dim1=-2, dim2=-1)))
                    self.scale_tril_raw.copy_(raw.to(dt))
                else:
                    shape = (N, M, D) if self.covariance_type == "diag" else (N, M)
                    if tuple(cov.shape) != shape:
                        raise ValueError(f"covariances: expected shape {shape}, got {tuple(cov.shape)}")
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
        return not (torch.is_grad_enabled() and (x.requires_grad or any(p.requires_grad for p in self.parameters())))

    @torch.no_grad()
    def _component_log_prob_kernel(self, flat: torch.Tensor) -> torch.Tensor:
        """Fused CPU kernels: (F, D) -> (F, N*M) in x's dtype (float64 sums for the diagonal
        and BLAS paths; full covariances up to _LANES_MAX_D dimensions vectorise over frames,
        in x's dtype after centring)."""
        N, M, D = self.n_states, self.n_components, self.n_features
        C = N * M
        dt = flat.numpy().dtype
        const = -0.5 * D * LOG_2PI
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
            if D <= _LANES_MAX_D:  # frames as the SIMD axis, in x's dtype
                out_t = np.empty((C, flat.shape[0]), dtype=dt)
                full = kernels.launch(kernels.gaussian_full_lanes, flat.shape[0] * C * D * D, flat.shape[0] // 256)
                full(
                    np.ascontiguousarray(xc.T.numpy()),
                    U.numpy().astype(dt),
                    Umu.numpy().astype(dt),
                    offset.astype(dt),
                    out_t,
                )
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
                y = torch.matmul(xc[s0 : s0 + n], Wt, out=buf[:n])
                quad(y.numpy(), umu, offset, out[s0 : s0 + n])
        else:
            lv = self.log_var.double()
            if self.covariance_type == "spherical":
                logdet = 0.5 * D * lv
                lv = lv[..., None].expand(N, M, D)
            else:
                logdet = 0.5 * lv.sum(-1)
            out = np.empty((flat.shape[0], C), dtype=dt)
            diag = kernels.launch(kernels.gaussian_diag_logprob, flat.shape[0] * C * D, flat.shape[0])
            diag(
                np.ascontiguousarray(flat.numpy()),
                np.ascontiguousarray(self.means.double().reshape(C, D).numpy()),
                np.ascontiguousarray(torch.exp(-lv).reshape(C, D).numpy()),
                (log_w - logdet.reshape(C) + const).numpy(),
                out,
            )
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
        const = -0.5 * D * LOG_2PI
        dt = flat.dtype  # evaluated in x's dtype (e.g. float64 for EM)
        means = self.means.to(dt)
        if self.covariance_type == "full":
            L = self.scale_tril().to(dt)  # (N, M, D, D)
            eye = torch.eye(D, dtype=L.dtype, device=L.device).expand_as(L)
            U = torch.linalg.solve_triangular(L, eye, upper=False)  # L^{-1}
            Umu = (U @ means[..., None]).squeeze(-1)  # (N, M, D)
            Wt = U.reshape(N * M * D, D).transpose(0, 1)  # (D, NMD)
            logdet = torch.diagonal(self.scale_tril_raw.to(dt), dim1=-2, dim2=-1).sum(-1)
            ones = torch.ones(D, 1, dtype=flat.dtype, device=flat.device)
            outs = []
            for s in range(0, F, chunk):
                z = (flat[s : s + chunk] @ Wt).reshape(-1, N * M, D) - Umu.reshape(N * M, D)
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
                d = flat[s : s + chunk, None, None, :] - means
                outs.append(-0.5 * (d * d * inv).sum(-1))
            quad = torch.cat(outs, 0) if outs else flat.new_zeros(0, N, M)
            comp = quad - logdet + const
        comp = comp + self.log_weights.to(dt)
        return comp.reshape(*lead, N, M)

    def log_prob(self, x: torch.Tensor) -> torch.Tensor:
        """x (..., D) -> (..., N) log b_n(x). A gradient through the parameters only (CPU,
        numba) comes from weighted statistics (``emission_grad``) instead of autograd of
        the per-frame ops."""
        if emission_grad.applies(self, x):
            return emission_grad.mixture_log_prob(self, x)
        comp = self.component_log_prob(x)
        if self.n_components == 1:
            return comp.squeeze(-1)
        if not torch.is_grad_enabled() or not comp.requires_grad:
            # the E-step scores these frames, then accumulates them: keep the components once
            self._last_components = (self._frames_key(x), comp)
        return torch.logsumexp(comp, -1)

    def _frames_key(self, x: torch.Tensor) -> tuple:
        """Identifies frames (storage, size, in-place version) under the current parameters."""
        return (x.data_ptr(), x.numel(), x._version, x.dtype, x.device, tuple(p._version for p in self.parameters()))

    def _cached_components(self, frames: torch.Tensor) -> torch.Tensor | None:
        cached = self.__dict__.pop("_last_components", None)
        if cached is not None and cached[0] == self._frames_key(frames):
            return cached[1].reshape(frames.shape[0], self.n_states, self.n_components)
        return None

    # ------------------------------------------------------------------ EM hooks
    def init_stats(self) -> dict[str, torch.Tensor]:
        N, M, D = self.n_states, self.n_components, self.n_features
        kw = dict(dtype=torch.float64, device=self.means.device)
        second = (N, M, D, D) if self.covariance_type == "full" else (N, M, D)
        return {
            "occupancy": torch.zeros(N, M, **kw),
            "sum_x": torch.zeros(N, M, D, **kw),
            "sum_xx": torch.zeros(*second, **kw),
        }

    @torch.no_grad()
    def accumulate(self, stats: dict[str, torch.Tensor], frames: torch.Tensor, state_weights: torch.Tensor) -> None:
        """Add the statistics of ``frames (F, D)`` with state posteriors ``state_weights (F, N)``
        (in place, float64): occupancy (N, M), sum_x (N, M, D), sum_xx (N, M, D, D) full or
        (N, M, D). Component responsibilities within each state are computed here."""
        if frames.dim() != 2 or frames.shape[1] != self.n_features:
            raise ValueError(f"frames: expected shape (F, {self.n_features}), got {tuple(frames.shape)}")
        if tuple(state_weights.shape) != (frames.shape[0], self.n_states):
            raise ValueError(
                f"state_weights: expected shape ({frames.shape[0]}, {self.n_states}), got {tuple(state_weights.shape)}"
            )
        N, M, D = self.n_states, self.n_components, self.n_features
        xd = frames.double()
        weights = state_weights.double()
        if M == 1:
            resp = weights[:, :, None]
        else:
            comp = self._cached_components(frames)
            if comp is None:
                comp = self.component_log_prob(frames)
            comp = comp.double()
            resp = torch.softmax(comp, -1) * weights[:, :, None]
        wk = resp.reshape(-1, N * M)
        stats["occupancy"] += wk.sum(0).reshape(N, M)
        stats["sum_x"] += (wk.T @ xd).reshape(N, M, D)
        if self.covariance_type == "full":
            # one batched GEMM per chunk of frames: sum_f w_fk x_f x_f^T = (w_k * X)^T X
            for s0 in range(0, xd.shape[0], _MATMUL_FRAMES):
                xs, ws = xd[s0 : s0 + _MATMUL_FRAMES], wk[s0 : s0 + _MATMUL_FRAMES]
                weighted = ws.T[:, :, None] * xs[None]  # (K, F, D)
                stats["sum_xx"] += torch.matmul(weighted.transpose(1, 2), xs).reshape(N, M, D, D)
        else:
            stats["sum_xx"] += (wk.T @ (xd * xd)).reshape(N, M, D)

    @torch.no_grad()
    def update(
        self,
        stats: dict[str, torch.Tensor],
        *,
        variance_floor: float | torch.Tensor | None = None,
        min_occupancy: float = 0.0,
        min_component_occupancy: float = 0.0,
        dead_components: str = "reseed",
        perturb: float = 0.2,
    ) -> dict[str, torch.Tensor]:
        """M-step from accumulated statistics (in place, on the emission's device, no host
        synchronisation).

        * a state with occupancy ``< min_occupancy`` (or zero) keeps all its parameters;
        * a component with occupancy ``< min_component_occupancy`` (or zero) is dead:
          ``dead_components="keep"`` keeps its old parameters, ``"remove"`` gives it weight 0,
          ``"reseed"`` replaces it by a split of the heaviest live component of its state;
        * variances are floored at ``variance_floor`` (a scalar or a (D,) tensor; None or 0
          switches the floor off), see ``floor_covariances``.

        Returns 0-d tensors floored_variances, skipped_components, reseeded_components,
        removed_components, non_finite (re-estimated values that are not finite, or covariances
        that are not positive definite: the parameters are then left unchanged) and the (N,)
        mask skipped_states.
        """
        if dead_components not in DEAD_COMPONENTS:
            raise ValueError(f"dead_components: expected one of {DEAD_COMPONENTS}, got {dead_components!r}")
        N, M, D = self.n_states, self.n_components, self.n_features
        ctype = self.covariance_type
        ow, om, oc = (self.weights.detach().double(), self.means.detach().double(), self.covariances.detach().double())
        occ = stats["occupancy"]
        zero = occ.new_zeros((), dtype=torch.long)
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
        report: dict[str, torch.Tensor] = {
            "floored_variances": zero,
            "skipped_components": zero,
            "reseeded_components": zero,
            "removed_components": zero,
        }
        if variance_floor is not None and not (isinstance(variance_floor, (int, float)) and variance_floor <= 0):
            floor = torch.as_tensor(variance_floor, dtype=torch.float64).to(cov.device)
            cov, report["floored_variances"] = floor_covariances(cov, floor.expand(D), ctype)
        st_safe = torch.where(state_ok, state_occ, torch.ones_like(state_occ))
        w = torch.where(comp_ok, occ, torch.zeros_like(occ)) / st_safe[:, None]
        w = torch.where(state_ok[:, None], w, ow)
        report["skipped_states"] = ~state_ok
        dead = state_ok[:, None] & ~comp_ok
        if M > 1:
            if dead_components == "keep":
                w = torch.where(dead, ow, w)
                w = w / w.sum(1, keepdim=True)
                report["skipped_components"] = dead.sum()
            elif dead_components == "remove":
                report["removed_components"] = dead.sum()
            else:
                w, mu, cov, report["reseeded_components"] = _reseed(w, mu, cov, dead, ctype, perturb)
        report["non_finite"] = self._write(w / w.sum(-1, keepdim=True), mu, cov)
        return report

    @torch.no_grad()
    def _write(self, weights: torch.Tensor, means: torch.Tensor, covariances: torch.Tensor) -> torch.Tensor:
        """Write re-estimated parameters without host synchronisation; returns how many values
        are invalid (non-finite, or covariances that are not positive definite), in which case
        nothing is written."""
        dt = self.means.dtype
        bad = sum((~torch.isfinite(t)).sum() for t in (weights, means, covariances))
        if self.covariance_type == "full":
            chol, info = torch.linalg.cholesky_ex(covariances)
            bad = bad + (info != 0).sum()
            diag = torch.diagonal(chol, dim1=-2, dim2=-1)
            raw = torch.tril(chol, -1) + torch.diag_embed(torch.log(diag.clamp_min(1e-300)))
            new_cov, old_cov = raw.to(dt), self.scale_tril_raw
        else:
            new_cov, old_cov = torch.log(covariances.clamp_min(1e-300)).to(dt), self.log_var
            bad = bad + (covariances <= 0).sum()
        ok = bad == 0
        old_w = self.weight_logits.detach().clone()
        self.weight_logits.copy_(torch.where(ok, torch.log(weights).clamp(min=-1e30).to(dt), old_w))
        self.means.copy_(torch.where(ok, means.to(dt), self.means))
        old_cov.copy_(torch.where(ok, new_cov, old_cov))
        return bad

    @torch.no_grad()
    def initialize(
        self,
        frames: torch.Tensor,
        states: torch.Tensor,
        *,
        variance_floor: torch.Tensor | None = None,
        generator: torch.Generator | None = None,
    ) -> None:
        """Per state, k-means over its frames gives the components (weights, means,
        covariances floored at ``variance_floor (D,)``); a state without frames gets the
        global mean and variance of ``frames``."""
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
        ws, mus, cvs = [], [], []
        for n in range(N):
            w, mu, cv = gmm_from_frames(
                frames[states == n], M, self.covariance_type, floor, generator, fallback=(g_mean, g_var)
            )
            ws.append(w)
            mus.append(mu)
            cvs.append(cv)
        w = torch.stack(ws)
        self.set_params(w / w.sum(-1, keepdim=True), torch.stack(mus), torch.stack(cvs))

    def split(self, n_components: int, perturb: float = 0.2) -> "GaussianMixture":
        """HTK-style growth to ``n_components``: the heaviest component of each state is split
        repeatedly, means moved by +-perturb standard deviations, weight halved."""
        M = self.n_components
        if not isinstance(n_components, int) or n_components < M:
            raise ValueError(f"n_components: cannot go from {M} to {n_components} components")
        w, mu, cv = split_components(
            self.weights.detach().double(),
            self.means.detach().double(),
            self.covariances.detach().double(),
            self.covariance_type,
            n_components,
            perturb,
        )
        return GaussianMixture.from_params(
            w / w.sum(-1, keepdim=True),
            mu,
            cv,
            covariance_type=self.covariance_type,
            dtype=self.dtype,
            device=self.means.device,
        )

    # ------------------------------------------------------------------ sampling
    @torch.no_grad()
    def sample(self, states: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Draw one frame per entry of ``states (...)`` -> (..., D)."""
        flat = states.reshape(-1)
        if self.n_components > 1:  # drawn on the CPU, where the generator lives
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


def floor_covariances(
    cov: torch.Tensor, floor: torch.Tensor, covariance_type: str
) -> tuple[torch.Tensor, torch.Tensor]:
    """Apply a per-dimension variance floor ``floor (D,)``; return (floored covariances,
    number of floored values as a 0-d tensor). No host synchronisation.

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
        w = (evecs * evals.clamp_min(1.0)[..., None, :]) @ evecs.transpose(-1, -2)
        out = w * (s[:, None] * s[None, :])
        # un-floored matrices stay bit-identical
        return (torch.where(need[..., None, None], 0.5 * (out + out.transpose(-1, -2)), cov), (evals < 1.0).sum())
    if covariance_type == "diag":
        return torch.maximum(cov, floor.expand_as(cov)), (cov < floor).sum()
    if covariance_type == "spherical":
        f = floor.mean()
        return cov.clamp_min(f), (cov < f).sum()
    raise ValueError(f"covariance_type: unknown {covariance_type!r}")


def _reseed(
    w: torch.Tensor, mu: torch.Tensor, cov: torch.Tensor, dead: torch.Tensor, covariance_type: str, perturb: float
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Replace each dead component (``dead (N, M)``) by a split of the heaviest live component
    of its state, component by component (vectorised over states, no host synchronisation).
    Returns the new weights, means, covariances and the number reseeded."""
    N, M, D = mu.shape
    w, mu, cov = w.clone(), mu.clone(), cov.clone()
    rows = torch.arange(N, device=w.device)
    count = dead.new_zeros((), dtype=torch.long)
    for m in range(M):
        j = torch.where(dead, torch.full_like(w, -1.0), w).argmax(1)  # (N,)
        do = dead[:, m] & (w[rows, j] > 0)
        sd = std_of(cov[rows, j], covariance_type, D)  # (N, D)
        m0 = mu[rows, j]
        mu_j, mu_m = m0 - perturb * sd, m0 + perturb * sd
        half = w[rows, j] / 2
        mu[rows, j] = torch.where(do[:, None], mu_j, mu[rows, j])
        mu[:, m] = torch.where(do[:, None], mu_m, mu[:, m])
        shape = (N,) + (1,) * (cov.dim() - 2)
        cov[:, m] = torch.where(do.reshape(shape), cov[rows, j], cov[:, m])
        w[rows, j] = torch.where(do, half, w[rows, j])
        w[:, m] = torch.where(do, half, w[:, m])
        count = count + do.sum()
    return w, mu, cov, count


def split_components(
    weights: torch.Tensor,
    means: torch.Tensor,
    covs: torch.Tensor,
    covariance_type: str,
    n_target: int,
    perturb: float = 0.2,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """HTK-style mixture growth: repeatedly split the heaviest component of each state,
    means moved by +-perturb standard deviations, weight halved, covariance copied."""
    N, M, D = means.shape
    if n_target < M:
        raise ValueError(f"n_components: cannot shrink mixture from {M} to {n_target}")
    w, mu, cv = weights.clone(), means.clone(), covs.clone()
    while w.shape[1] < n_target:
        j = w.argmax(1)  # (N,)
        idx = torch.arange(N, device=w.device)
        sd = std_of(cv[idx, j], covariance_type, D)  # (N, D)
        m0 = mu[idx, j]
        mu[idx, j] = m0 - perturb * sd
        mu = torch.cat([mu, (m0 + perturb * sd)[:, None]], 1)
        w[idx, j] = w[idx, j] / 2
        w = torch.cat([w, w[idx, j][:, None]], 1)
        cv = torch.cat([cv, cv[idx, j][:, None]], 1)
    return w, mu, cv


def kmeans(
    x: torch.Tensor, k: int, n_iter: int = 25, generator: torch.Generator | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Lloyd's k-means with k-means++ seeding (the generator draws on the CPU). Returns
    (centers (k, D), labels (F,)).

    Works with fewer distinct points than ``k``: surplus centers duplicate existing ones and get
    no points (the caller treats empty clusters)."""
    x = x.double()
    F = x.shape[0]
    if F == 0:
        raise ValueError("x: k-means needs at least one frame")
    idx = int(torch.randint(F, (1,), generator=generator))
    centers = [x[idx]]
    d2 = ((x - centers[0]) ** 2).sum(1)
    for _ in range(1, k):
        tot = d2.sum()
        if tot <= 0:
            idx = int(torch.randint(F, (1,), generator=generator))
        else:
            idx = int(torch.multinomial((d2 / tot).cpu(), 1, generator=generator))
        centers.append(x[idx])
        d2 = torch.minimum(d2, ((x - x[idx]) ** 2).sum(1))
    c = torch.stack(centers)
    labels = torch.zeros(F, dtype=torch.long, device=x.device)
    for it in range(n_iter):
        dist = torch.cdist(x, c)
        new = dist.argmin(1)
        if it > 0 and bool((new == labels).all()):
            break
        labels = new
        cnt = torch.zeros(k, dtype=torch.float64, device=x.device).index_add_(
            0, labels, torch.ones(F, dtype=torch.float64, device=x.device)
        )
        sums = torch.zeros_like(c).index_add_(0, labels, x)
        c = torch.where(cnt[:, None] > 0, sums / cnt.clamp_min(1)[:, None], c)
    return c, labels


def gmm_from_frames(
    frames: torch.Tensor,
    n_components: int,
    covariance_type: str,
    floor: torch.Tensor,
    generator: torch.Generator | None = None,
    fallback: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Weights (M,), means (M, D), covariances of a mixture fitted by k-means to ``frames``.

    ``fallback = (mean, var)`` is used where there are too few frames (state with no data)."""
    D = floor.shape[0]
    M = n_components
    kw = dict(dtype=torch.float64, device=floor.device)
    g_mean, g_var = fallback if fallback is not None else (None, None)
    if frames.shape[0] == 0:
        mean = g_mean if g_mean is not None else torch.zeros(D, **kw)
        var = g_var if g_var is not None else torch.ones(D, **kw)
        means = mean.double()[None].expand(M, D).clone()
        var = torch.maximum(var.double(), floor.double())
        w = torch.full((M,), 1.0 / M, **kw)
        return w, means, _cov_from_var(var, M, covariance_type)
    frames = frames.double()
    if M == 1:
        labels = torch.zeros(frames.shape[0], dtype=torch.long, device=frames.device)
        centers = frames.mean(0, keepdim=True)
    else:
        centers, labels = kmeans(frames, M, generator=generator)
    pooled_var = (
        frames.var(0, unbiased=False)
        if frames.shape[0] > 1
        else (g_var.double() if g_var is not None else torch.ones(D, **kw))
    )
    w = torch.stack([(labels == m).sum() for m in range(M)]).double()
    covs = []
    for m in range(M):
        fm = frames[labels == m]
        if fm.shape[0] >= 2:
            d = fm - fm.mean(0)
            if covariance_type == "full":
                c = d.T @ d / fm.shape[0]
            else:
                c = (d * d).mean(0)
                if covariance_type == "spherical":
                    c = c.mean()
        else:
            c = _cov_from_var(pooled_var, 1, covariance_type)[0]
        covs.append(c)
    cov = torch.stack(covs)
    if covariance_type == "full":
        # shrink a little towards the diagonal so small clusters stay positive definite
        cov = 0.9 * cov + 0.1 * torch.diag_embed(torch.diagonal(cov, dim1=-2, dim2=-1))
    cov, _ = floor_covariances(cov, floor.double(), covariance_type)
    w = (w + 1e-3) / (w + 1e-3).sum()
    return w, centers, cov


def _cov_from_var(var: torch.Tensor, M: int, covariance_type: str) -> torch.Tensor:
    D = var.shape[0]
    if covariance_type == "full":
        return torch.diag_embed(var)[None].expand(M, D, D).clone()
    if covariance_type == "diag":
        return var[None].expand(M, D).clone()
    return var.mean()[None].expand(M).clone()


def std_of(cov: torch.Tensor, covariance_type: str, n_features: int) -> torch.Tensor:
    """Per-dimension standard deviations (..., D) of covariances of any type."""
    if covariance_type == "full":
        return torch.diagonal(cov, dim1=-2, dim2=-1).clamp_min(0).sqrt()
    if covariance_type == "diag":
        return cov.clamp_min(0).sqrt()
    return cov.clamp_min(0).sqrt()[..., None].expand(*cov.shape, n_features)
