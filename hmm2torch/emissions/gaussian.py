"""Gaussian-mixture emissions: M components per state, full / diagonal / spherical covariances;
densities on the fused CPU kernels (numba) or in torch, EM statistics, initialisation by k-means,
mixture growth and sampling."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from .. import density_kernels, kernels, kernels_many
from . import gaussian_grad
from ..validation import as_tensor, check_finite, check_probabilities
from .base import Emission, EmissionScores
from .gaussian_densities import _MATMUL_FRAMES, component_log_prob_kernel, component_log_prob_torch
from .gaussian_ops import (
    COVARIANCE_TYPES,
    DEAD_COMPONENTS,
    _reseed,
    floor_covariances,
    gmm_from_frames,
    split_components,
)
from . import missing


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

    def _use_fused(self, x: torch.Tensor) -> bool:
        """Whether ``density_kernels.mixture_log_densities`` serves x: what ``_use_kernel``
        asks, float32 / float64 frames and finite parameters (the torch path propagates
        non-finite values instead of refusing them)."""
        if x.dtype not in (torch.float32, torch.float64) or not self._use_kernel(x):
            return False
        # numpy: a torch reduction would enter a parallel region for these few values
        return all(np.isfinite(p.detach().numpy()).all() for p in (self.means, self._covariance_parameter()))

    def _covariance_parameter(self) -> torch.Tensor:
        return self.scale_tril_raw if self.covariance_type == "full" else self.log_var

    def _fused(self, x: torch.Tensor, responsibilities: bool) -> tuple[torch.Tensor, torch.Tensor | None]:
        """x (..., D) -> (log b_n(x) (..., N) in x's dtype, component responsibilities
        (..., N, M) float64 or None), one pass of the fused CPU kernel."""
        cov = self._covariance_parameter()
        cov_kw = {"cholesky_log_diag": cov} if self.covariance_type == "full" else {"log_variances": cov}
        return density_kernels.mixture_log_densities(
            x, self.weight_logits, self.means, responsibilities=responsibilities, **cov_kw
        )

    def component_log_prob(self, x: torch.Tensor) -> torch.Tensor:
        """x (..., D) -> (..., N, M): log c_nm + log N(x; mu_nm, Sigma_nm), on the CPU
        kernels when no gradient is recorded, else in torch (``gaussian_densities``)."""
        N, M, D = self.n_states, self.n_components, self.n_features
        lead = x.shape[:-1]
        flat = x.reshape(-1, D)
        if self._use_kernel(x):
            return component_log_prob_kernel(self, flat).reshape(*lead, N, M)
        return component_log_prob_torch(self, flat).reshape(*lead, N, M)

    def score(self, x: torch.Tensor) -> EmissionScores:
        """x (..., D) -> log b_n(x) (..., N) and, with several components, the component
        responsibilities within each state (..., N, M) (float64, the softmax over m of the
        component log-densities) that ``accumulate`` uses. On the CPU without a gradient both
        come from one pass of the fused kernel (``density_kernels``), else from torch."""
        M = self.n_components
        if self._use_fused(x):
            log_prob, responsibilities = self._fused(x, responsibilities=M > 1)
            return EmissionScores(log_prob, responsibilities)
        comp = self.component_log_prob(x)
        if M == 1:
            return EmissionScores(comp.squeeze(-1))
        return EmissionScores(torch.logsumexp(comp, -1), torch.softmax(comp.double(), -1))

    def score_missing(self, x: torch.Tensor) -> EmissionScores:
        """x (..., D) with NaN at the missing readings -> log-densities (..., N) of the observed
        readings (the missing ones integrated out, see ``emissions.missing``), the component
        responsibilities within each state (..., N, M) (float64; None with one component) and
        the ``observed`` mask; a fully observed ``x`` is ``score``'s."""
        observed = missing.observed_mask(x)
        if bool(observed.all()):
            return self.score(x)
        lead = x.shape[:-1]
        comp = missing.component_log_prob(self, x.reshape(-1, self.n_features), observed.reshape(-1, self.n_features))
        comp = comp.reshape(*lead, self.n_states, self.n_components)
        log_prob = comp.squeeze(-1) if self.n_components == 1 else torch.logsumexp(comp, -1)
        # a frame with nothing observed: the integral of the whole density, exactly 0
        log_prob = torch.where(observed.any(-1, keepdim=True), log_prob, torch.zeros_like(log_prob))
        within = torch.softmax(comp.double(), -1) if self.n_components > 1 else None
        return EmissionScores(log_prob, within, observed)

    def log_prob(self, x: torch.Tensor) -> torch.Tensor:
        """x (..., D) -> (..., N) log b_n(x): the fused CPU kernel without a gradient; a
        gradient through the parameters only (CPU, numba) comes from weighted statistics
        (``gaussian_grad``) instead of autograd of the per-frame ops; else torch."""
        if gaussian_grad.applies(self, x):
            return gaussian_grad.mixture_log_prob(self, x)
        if self._use_fused(x):
            return self._fused(x, responsibilities=False)[0]
        comp = self.component_log_prob(x)
        return comp.squeeze(-1) if self.n_components == 1 else torch.logsumexp(comp, -1)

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
    def accumulate(
        self,
        stats: dict[str, torch.Tensor],
        frames: torch.Tensor,
        state_weights: torch.Tensor,
        scores: EmissionScores | None = None,
    ) -> None:
        """Add the statistics of ``frames (F, D)`` with state posteriors ``state_weights (F, N)``
        (in place, float64): occupancy (N, M), sum_x (N, M, D), sum_xx (N, M, D, D) full or
        (N, M, D). Component responsibilities within each state come from
        ``scores.within_state`` (what ``score`` gave for these frames), else from ``score``."""
        if frames.dim() != 2 or frames.shape[1] != self.n_features:
            raise ValueError(f"frames: expected shape (F, {self.n_features}), got {tuple(frames.shape)}")
        if tuple(state_weights.shape) != (frames.shape[0], self.n_states):
            raise ValueError(
                f"state_weights: expected shape ({frames.shape[0]}, {self.n_states}), got {tuple(state_weights.shape)}"
            )
        if scores is not None and scores.observed is not None:  # missing readings: expected statistics
            observed = scores.observed.reshape(frames.shape)
            missing.accumulate(self, stats, frames, observed, state_weights, scores.within_state)
            return
        N, M, D = self.n_states, self.n_components, self.n_features
        within = None
        if M > 1:
            if scores is not None and scores.within_state is not None:
                within = scores.within_state
                if within.numel() != frames.shape[0] * N * M:
                    raise ValueError(
                        f"scores: expected the component responsibilities of {frames.shape[0]} frames "
                        f"({N} states x {M} components), got shape {tuple(within.shape)}"
                    )
                within = within.reshape(frames.shape[0], N, M)
            else:
                within = self.score(frames).within_state
        if self._use_kernel(frames) and frames.shape[0] > 0:
            self._accumulate_kernel(stats, frames, state_weights, within)
            return
        frames64 = frames.double()
        state_weights64 = state_weights.double()
        if M == 1:
            responsibilities = state_weights64[:, :, None]
        else:
            responsibilities = within.double() * state_weights64[:, :, None]
        component_weights = responsibilities.reshape(-1, N * M)
        stats["occupancy"] += component_weights.sum(0).reshape(N, M)
        stats["sum_x"] += (component_weights.T @ frames64).reshape(N, M, D)
        if self.covariance_type == "full":
            # one batched GEMM per chunk of frames: sum_f w_fk x_f x_f^T = (w_k * X)^T X
            for first in range(0, frames64.shape[0], _MATMUL_FRAMES):
                frame_chunk, weight_chunk = (
                    frames64[first : first + _MATMUL_FRAMES],
                    component_weights[first : first + _MATMUL_FRAMES],
                )
                weighted = weight_chunk.T[:, :, None] * frame_chunk[None]  # (K, F, D)
                stats["sum_xx"] += torch.matmul(weighted.transpose(1, 2), frame_chunk).reshape(N, M, D, D)
        else:
            stats["sum_xx"] += (component_weights.T @ (frames64 * frames64)).reshape(N, M, D)

    def _accumulate_kernel(
        self,
        stats: dict[str, torch.Tensor],
        frames: torch.Tensor,
        state_weights: torch.Tensor,
        within: torch.Tensor | None,
    ) -> None:
        """The same statistics in one pass of ``density_kernels.mixture_moments`` (CPU, float64
        arithmetic): frames (F, D), state_weights (F, N) and the component responsibilities
        within (F, N, M) or None, read as they are (no weighted or transposed copies)."""
        full = self.covariance_type == "full"
        resp = None if within is None else np.asarray(within.detach().numpy(), dtype=np.float64)
        s0, s1, s2 = density_kernels.mixture_statistics(
            frames.detach().numpy(),
            state_weights.detach().numpy(),
            resp,
            full,
            np.zeros(self.n_features),
        )
        stats["occupancy"] += torch.from_numpy(s0).reshape(stats["occupancy"].shape)
        stats["sum_x"] += torch.from_numpy(s1).reshape(stats["sum_x"].shape)
        stats["sum_xx"] += torch.from_numpy(s2).reshape(stats["sum_xx"].shape)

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
        mask skipped_states. ``update_many`` does the same for several mixtures at once.
        """
        return update_many(
            [self],
            [stats],
            [variance_floor],
            min_occupancy=min_occupancy,
            min_component_occupancy=min_component_occupancy,
            dead_components=dead_components,
            perturb=perturb,
        )[0]

    def _old_params(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        return self.weights.detach().double(), self.means.detach().double(), self.covariances.detach().double()

    @torch.no_grad()
    def _commit(self, ok: torch.Tensor, logits: torch.Tensor, means: torch.Tensor, cov_param: torch.Tensor) -> None:
        """Write encoded parameters (``_encode``) where ``ok`` (0-d bool), without host
        synchronisation."""
        dt = self.means.dtype
        old_w = self.weight_logits.detach().clone()
        self.weight_logits.copy_(torch.where(ok, logits.to(dt), old_w))
        self.means.copy_(torch.where(ok, means.to(dt), self.means))
        old_cov = self._covariance_parameter()
        old_cov.copy_(torch.where(ok, cov_param.to(dt), old_cov))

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


# ---------------------------------------------------------------------- scoring over mixtures


@torch.no_grad()
def score_many(mixtures: list[GaussianMixture], xs: list[torch.Tensor]) -> list[EmissionScores]:
    """``GaussianMixture.score`` of several mixtures, each on its own frames ``xs[g] (..., D)``:
    the mixtures the fused kernel serves, of one shape (components, features, covariance
    type, frames' dtype), in one kernel call (``density_kernels.mixture_log_densities_many``);
    the others one by one. Equal to scoring each mixture on its own."""
    if len(mixtures) != len(xs):
        raise ValueError("mixtures: expected as many mixtures as frame tensors (xs)")
    scores: list[EmissionScores | None] = [None] * len(mixtures)
    groups: dict[tuple, list[int]] = {}
    for g, (mixture, x) in enumerate(zip(mixtures, xs)):
        if type(mixture) is GaussianMixture and mixture._use_fused(x):
            key = (mixture.n_components, mixture.n_features, mixture.covariance_type, x.dtype)
            groups.setdefault(key, []).append(g)
        else:
            scores[g] = mixture.score(x)
    for (M, _, covariance_type, _), members in groups.items():
        cov_key = "cholesky_log_diag" if covariance_type == "full" else "log_variances"
        results = density_kernels.mixture_log_densities_many(
            [xs[g] for g in members],
            [mixtures[g].weight_logits for g in members],
            [mixtures[g].means for g in members],
            responsibilities=M > 1,
            **{cov_key: [mixtures[g]._covariance_parameter() for g in members]},
        )
        for g, (log_prob, responsibilities) in zip(members, results):
            scores[g] = EmissionScores(log_prob, responsibilities)
    return scores


@torch.no_grad()
def accumulate_many(
    mixtures: list[GaussianMixture],
    stats: list[dict[str, torch.Tensor]],
    frames: list[torch.Tensor],
    state_weights: list[torch.Tensor],
    scores: list[EmissionScores | None],
) -> None:
    """``GaussianMixture.accumulate`` of several mixtures, each on its own frames
    (``frames[g] (F_g, D)``, ``state_weights[g] (F_g, N)``, ``scores[g]`` as ``accumulate``
    takes them): the fully observed ones of one shape (states, components, features,
    covariance type, frames' dtype) that the moments kernel serves in one call
    (``kernels_many.mixture_statistics_many``, the mixtures over the threads); the others one
    by one. Equal to accumulating each mixture on its own."""
    if not (len(mixtures) == len(stats) == len(frames) == len(state_weights) == len(scores)):
        raise ValueError("mixtures: expected as many mixtures as statistics, frames, weights and scores")
    groups: dict[tuple, list[int]] = {}
    for g, (mixture, x, w, sc) in enumerate(zip(mixtures, frames, state_weights, scores)):
        M = getattr(mixture, "n_components", 1)
        served = (
            type(mixture) is GaussianMixture
            and mixture._use_kernel(x)
            and x.dim() == 2
            and x.shape[0] > 0
            and tuple(x.shape) == (w.shape[0], mixture.n_features)
            and tuple(w.shape) == (x.shape[0], mixture.n_states)
            and (sc is None or sc.observed is None)
            and (M == 1 or (sc is not None and sc.within_state is not None))
        )
        if not served:
            mixture.accumulate(stats[g], x, w, sc)
            continue
        key = (mixture.n_states, M, mixture.n_features, mixture.covariance_type, x.dtype)
        groups.setdefault(key, []).append(g)
    for (N, M, _, covariance_type, _), members in groups.items():
        if len(members) < 2:
            g = members[0]
            mixtures[g].accumulate(stats[g], frames[g], state_weights[g], scores[g])
            continue
        resps = []
        for g in members:
            within = scores[g].within_state if M > 1 else None
            if within is not None and within.numel() != frames[g].shape[0] * N * M:
                raise ValueError(
                    f"scores[{g}]: expected the component responsibilities of {frames[g].shape[0]} frames "
                    f"({N} states x {M} components), got shape {tuple(within.shape)}"
                )
            resps.append(None if within is None else within.detach().reshape(-1, N, M).numpy())
        sums = kernels_many.mixture_statistics_many(
            [frames[g].detach().numpy() for g in members],
            [state_weights[g].detach().numpy() for g in members],
            resps,
            covariance_type == "full",
        )
        for g, (s0, s1, s2) in zip(members, sums):
            st = stats[g]
            st["occupancy"] += torch.from_numpy(s0).reshape(st["occupancy"].shape)
            st["sum_x"] += torch.from_numpy(s1).reshape(st["sum_x"].shape)
            st["sum_xx"] += torch.from_numpy(s2).reshape(st["sum_xx"].shape)


# ---------------------------------------------------------------------- M-step over mixtures


def _signature(mixture: GaussianMixture, floor) -> tuple:
    return (
        mixture.n_components,
        mixture.n_features,
        mixture.covariance_type,
        mixture.means.dtype,
        mixture.means.device,
        _floor_off(floor),
    )


def _floor_off(floor) -> bool:
    return floor is None or (isinstance(floor, (int, float)) and floor <= 0)


def _reestimate(
    old_weights: torch.Tensor,
    old_means: torch.Tensor,
    old_covariances: torch.Tensor,
    stats: dict[str, torch.Tensor],
    covariance_type: str,
    floor: torch.Tensor | None,
    min_occupancy: float,
    min_component_occupancy: float,
    dead_components: str,
    perturb: float,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, dict[str, torch.Tensor]]:
    """The M-step of ``GaussianMixture.update`` on plain tensors of N states (float64):
    old weights (N, M), means (N, M, D), covariances; statistics as ``init_stats``; floor
    None or (N, D). Returns the new (weights, means, covariances) and per-state (N,)
    counts floored_variances, skipped_components, reseeded_components, removed_components
    and the mask skipped_states. Every state is independent of the others."""
    N, M, D = old_means.shape
    component_occupancy = stats["occupancy"]
    zero = component_occupancy.new_zeros(N, dtype=torch.long)
    state_occupancy = component_occupancy.sum(1)
    state_updated = (state_occupancy > 0) & (state_occupancy >= min_occupancy)
    component_alive = (
        (component_occupancy > 0) & (component_occupancy >= min_component_occupancy) & state_updated[:, None]
    )
    component_divisor = torch.where(component_alive, component_occupancy, torch.ones_like(component_occupancy))
    means = stats["sum_x"] / component_divisor[..., None]
    if covariance_type == "full":
        covariances = stats["sum_xx"] / component_divisor[..., None, None] - means[..., :, None] * means[..., None, :]
        covariances = 0.5 * (covariances + covariances.transpose(-1, -2))
    else:
        variances = (stats["sum_xx"] / component_divisor[..., None] - means * means).clamp_min(0)
        covariances = variances if covariance_type == "diag" else variances.mean(-1)
    means = torch.where(component_alive[..., None], means, old_means)
    shape = (N, M) + (1,) * (covariances.dim() - 2)
    covariances = torch.where(component_alive.reshape(shape), covariances, old_covariances)
    report = {
        "floored_variances": zero,
        "skipped_components": zero,
        "reseeded_components": zero,
        "removed_components": zero,
    }
    if floor is not None:
        covariances, report["floored_variances"] = floor_covariances(
            covariances, floor, covariance_type, per_state=True
        )
    state_divisor = torch.where(state_updated, state_occupancy, torch.ones_like(state_occupancy))
    weights = (
        torch.where(component_alive, component_occupancy, torch.zeros_like(component_occupancy))
        / state_divisor[:, None]
    )
    weights = torch.where(state_updated[:, None], weights, old_weights)
    report["skipped_states"] = ~state_updated
    dead_mask = state_updated[:, None] & ~component_alive
    if M > 1:
        if dead_components == "keep":
            weights = torch.where(dead_mask, old_weights, weights)
            weights = weights / weights.sum(1, keepdim=True)
            report["skipped_components"] = dead_mask.sum(1)
        elif dead_components == "remove":
            report["removed_components"] = dead_mask.sum(1)
        else:
            weights, means, covariances, report["reseeded_components"] = _reseed(
                weights, means, covariances, dead_mask, covariance_type, perturb
            )
    return weights / weights.sum(-1, keepdim=True), means, covariances, report


def _encode(
    weights: torch.Tensor, means: torch.Tensor, covariances: torch.Tensor, covariance_type: str
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Probability-space parameters of N states -> (weight logits, means, covariance
    parameter (Cholesky factor with its log-diagonal, or log-variances), invalid values per
    state (N,): non-finite, or covariances that are not positive definite)."""
    N = weights.shape[0]
    bad = sum((~torch.isfinite(t)).reshape(N, -1).sum(1) for t in (weights, means, covariances))
    if covariance_type == "full":
        chol, info = torch.linalg.cholesky_ex(covariances)
        bad = bad + (info != 0).reshape(N, -1).sum(1)
        diag = torch.diagonal(chol, dim1=-2, dim2=-1)
        cov_param = torch.tril(chol, -1) + torch.diag_embed(torch.log(diag.clamp_min(1e-300)))
    else:
        cov_param = torch.log(covariances.clamp_min(1e-300))
        bad = bad + (covariances <= 0).reshape(N, -1).sum(1)
    return torch.log(weights).clamp(min=-1e30), means, cov_param, bad


@torch.no_grad()
def update_many(
    mixtures: list[GaussianMixture],
    stats: list[dict[str, torch.Tensor]],
    variance_floors: list[float | torch.Tensor | None],
    *,
    min_occupancy: float = 0.0,
    min_component_occupancy: float = 0.0,
    dead_components: str = "reseed",
    perturb: float = 0.2,
) -> list[dict[str, torch.Tensor]]:
    """``GaussianMixture.update`` of several mixtures (each with its statistics and variance
    floor) as batched tensor ops over all their states: mixtures of one shape (components,
    features, covariance type, dtype, device) are stacked along the state axis and re-estimated,
    floored (eigenvalues), reseeded and factorised (Cholesky) together; each mixture keeps its
    own report and its own all-or-nothing write. Returns one report per mixture, as ``update``."""
    if dead_components not in DEAD_COMPONENTS:
        raise ValueError(f"dead_components: expected one of {DEAD_COMPONENTS}, got {dead_components!r}")
    if not (len(mixtures) == len(stats) == len(variance_floors)):
        raise ValueError("mixtures: expected as many mixtures as statistics and variance floors")
    groups: dict[tuple, list[int]] = {}
    for i, (mixture, floor) in enumerate(zip(mixtures, variance_floors)):
        if not isinstance(mixture, GaussianMixture):
            raise ValueError(f"mixtures[{i}]: expected a GaussianMixture, got {type(mixture).__name__}")
        groups.setdefault(_signature(mixture, floor), []).append(i)
    reports: list[dict[str, torch.Tensor]] = [{} for _ in mixtures]
    for (M, D, covariance_type, _, device, floor_off), members in groups.items():
        sizes = [mixtures[i].n_states for i in members]
        old = [mixtures[i]._old_params() for i in members]
        old_w, old_mu, old_cov = (torch.cat([o[k] for o in old]) for k in range(3))
        stacked = {key: torch.cat([stats[i][key] for i in members]) for key in stats[members[0]]}
        floor = None
        if not floor_off:
            floor = torch.cat(
                [
                    torch.as_tensor(variance_floors[i], dtype=torch.float64).to(device).expand(n, D)
                    for i, n in zip(members, sizes)
                ]
            )
        weights, means, covariances, per_state = _reestimate(
            old_w,
            old_mu,
            old_cov,
            stacked,
            covariance_type,
            floor,
            min_occupancy,
            min_component_occupancy,
            dead_components,
            perturb,
        )
        logits, means, cov_param, bad = _encode(weights, means, covariances, covariance_type)
        first = 0
        for i, n in zip(members, sizes):
            part = slice(first, first + n)
            first += n
            report = {k: v[part].sum() for k, v in per_state.items() if k != "skipped_states"}
            report["skipped_states"] = per_state["skipped_states"][part]
            report["non_finite"] = bad[part].sum()
            mixtures[i]._commit(report["non_finite"] == 0, logits[part], means[part], cov_param[part])
            reports[i] = report
    return reports
