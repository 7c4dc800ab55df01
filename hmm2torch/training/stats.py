"""Sufficient statistics of an HMM2 (float64) and the M-step formulas on count tensors.

Transition counts follow the paper (Aycard, Mari & Washington, Baum-Welch section):

* ``start[i]      = sum_seq gamma_1(i)``
* ``trans1[j, k]  = sum_seq P(q_1 = j, q_2 = k | O)`` (the first step)
* ``trans2[i,j,k] = sum_seq sum_t eta_t(i, j, k)``
* ``end1[j]``, ``end2[i, j]`` ending counts (used when the model has explicit exits).

Second-order normalisation ``a[i,j,k] = sum_t eta(i,j,k) / sum_t xi(i,j)`` where
``sum_t xi_t(i,j) = sum_k sum_t eta_t(i,j,k)`` (plus the exit count with ``end="exit"``).
First-order normalisation: counts summed over ``i`` and the first-step transitions pooled with
them, ``a[j,k] = (sum_i,t eta(i,j,k) + trans1[j,k]) / sum_k (...)``, written back both as
``trans1`` and as ``trans2[i,j,k] = a[j,k]`` - an exact first-order HMM expressed as an HMM2.

Emission statistics per state ``n`` and mixture component ``m``: occupancy
``occ[n,m] = sum_t gamma_t(n) r_t(m|n)``, ``sum_x[n,m] = sum_t gamma r x_t`` and second moments
``sum_xx[n,m]`` (D x D for full covariances, D for diag/spherical).
"""
from __future__ import annotations

from dataclasses import dataclass, fields

import torch
from torch import Tensor

NORMALIZATIONS = ("second_order", "first_order")


@dataclass
class HMM2Stats:
    start: Tensor      # (N,)
    trans1: Tensor     # (N, N)
    trans2: Tensor     # (N, N, N)
    end1: Tensor       # (N,)
    end2: Tensor       # (N, N)
    occ: Tensor        # (N, M)
    sum_x: Tensor      # (N, M, D)
    sum_xx: Tensor     # (N, M, D, D) full | (N, M, D) diag/spherical
    log_lik: Tensor    # () total log-likelihood of the accumulated data
    n_frames: Tensor   # ()
    n_seqs: Tensor     # ()

    @staticmethod
    def zeros(n_states: int, n_components: int, dim: int, full: bool,
              device: torch.device | str = "cpu") -> "HMM2Stats":
        N, M, D = n_states, n_components, dim
        z = lambda *s: torch.zeros(*s, dtype=torch.float64, device=device)  # noqa: E731
        return HMM2Stats(z(N), z(N, N), z(N, N, N), z(N), z(N, N), z(N, M), z(N, M, D),
                         z(N, M, D, D) if full else z(N, M, D), z(()), z(()), z(()))

    def tensors(self) -> list[Tensor]:
        return [getattr(self, f.name) for f in fields(self)]

    def __iadd__(self, other: "HMM2Stats") -> "HMM2Stats":
        for a, b in zip(self.tensors(), other.tensors()):
            a += b
        return self

    def flatten(self) -> Tensor:
        """All statistics as one float64 vector (for all-reduce across processes)."""
        return torch.cat([t.reshape(-1) for t in self.tensors()])

    def load_flat(self, flat: Tensor) -> "HMM2Stats":
        off = 0
        for t in self.tensors():
            n = t.numel()
            t.copy_(flat[off:off + n].reshape(t.shape))
            off += n
        return self

    def clone(self) -> "HMM2Stats":
        return HMM2Stats(*[t.clone() for t in self.tensors()])


def _normalise_rows(counts: Tensor, extra: Tensor | None, old: Tensor, old_extra: Tensor | None,
                    min_count: float) -> tuple[Tensor, Tensor | None, int]:
    """Row-normalise ``counts (..., K)`` (+ an optional extra column such as an exit count).

    Rows whose total is below ``min_count`` (or zero) keep their old values. Returns the new
    rows, the new extra column and the number of rows kept."""
    tot = counts.sum(-1)
    if extra is not None:
        tot = tot + extra
    keep = (tot <= 0) | (tot < min_count)
    safe = torch.where(keep, torch.ones_like(tot), tot)
    new = torch.where(keep[..., None], old.to(counts), counts / safe[..., None])
    new_extra = None
    if extra is not None:
        new_extra = torch.where(keep, old_extra.to(counts), extra / safe)
    # rows that hold no allowed entry at all (pairs that cannot occur) are not counted
    live = old.to(counts).sum(-1) > 0
    return new, new_extra, int((keep & live).sum())


def mstep_transitions(stats: HMM2Stats, old: dict[str, Tensor], normalization: str = "second_order",
                      exits: bool = False, min_count: float = 0.0
                      ) -> tuple[dict[str, Tensor], int]:
    """Re-estimate ``start_probs, trans1, trans2`` (and ``exit1, exit2`` when ``exits``).

    ``old`` holds the current values (float64), used for rows without data. Returns the new
    parameters and the number of rows that kept their old values.
    """
    if normalization not in NORMALIZATIONS:
        raise ValueError(f"normalization: expected one of {NORMALIZATIONS}, got {normalization!r}")
    out: dict[str, Tensor] = {}
    skipped = 0
    start, _, k = _normalise_rows(stats.start, None, old["start_probs"], None, 0.0)
    out["start_probs"] = start
    skipped += k
    if normalization == "second_order":
        t2, e2, k2 = _normalise_rows(stats.trans2, stats.end2 if exits else None, old["trans2"],
                                     old.get("exit2"), min_count)
        t1, e1, k1 = _normalise_rows(stats.trans1, stats.end1 if exits else None, old["trans1"],
                                     old.get("exit1"), min_count)
        out.update(trans1=t1, trans2=t2)
        if exits:
            out.update(exit1=e1, exit2=e2)
        skipped += k1 + k2
    else:
        pooled = stats.trans2.sum(0) + stats.trans1                      # (N, N)
        pooled_end = (stats.end2.sum(0) + stats.end1) if exits else None  # (N,)
        # the old first-order matrix: trans1 (a first-order model has trans2[i] == trans1)
        a, e, k1 = _normalise_rows(pooled, pooled_end, old["trans1"], old.get("exit1"), min_count)
        N = a.shape[0]
        out.update(trans1=a, trans2=a[None].expand(N, N, N).clone())
        if exits:
            out.update(exit1=e, exit2=e[None].expand(N, N).clone())
        skipped += k1
    return out, skipped


# --------------------------------------------------------------------------- Gaussian mixtures

def component_log_prob(x: Tensor, weights: Tensor, means: Tensor, covs: Tensor,
                       covariance_type: str) -> Tensor:
    """log(c_nm N(x_f; mu_nm, Sigma_nm)) for frames ``x (F, D)`` -> ``(F, N, M)`` (float64)."""
    x = x.double()
    means, covs, weights = means.double(), covs.double(), weights.double()
    N, M, D = means.shape
    LOG2PI = 1.8378770664093453
    with torch.no_grad():
        logw = torch.log(weights)
    if covariance_type == "full":
        L = torch.linalg.cholesky(covs.reshape(N * M, D, D))              # (K, D, D)
        eye = torch.eye(D, dtype=x.dtype, device=x.device).expand(N * M, D, D)
        Linv = torch.linalg.solve_triangular(L, eye, upper=False)        # (K, D, D)
        y = torch.einsum("fd,ked->kfe", x, Linv) - \
            torch.einsum("kd,ked->ke", means.reshape(N * M, D), Linv)[:, None, :]
        maha = (y * y).sum(-1)                                            # (K, F)
        logdet = 2 * torch.log(torch.diagonal(L, dim1=-2, dim2=-1)).sum(-1)  # (K,)
        lp = -0.5 * (maha + logdet[:, None] + D * LOG2PI)
        return lp.T.reshape(-1, N, M) + logw
    if covariance_type == "diag":
        var = covs                                                        # (N, M, D)
    elif covariance_type == "spherical":
        var = covs[..., None].expand(N, M, D)
    else:
        raise ValueError(f"covariance_type: unknown {covariance_type!r}")
    prec = 1.0 / var
    # sum_d (x-mu)^2/var = x^2 . prec - 2 x . (mu prec) + mu^2 . prec
    maha = (x * x) @ prec.reshape(-1, D).T - 2 * x @ (means * prec).reshape(-1, D).T \
        + (means * means * prec).sum(-1).reshape(1, -1)
    logdet = torch.log(var).sum(-1).reshape(1, -1)
    lp = -0.5 * (maha.clamp_min(0) + logdet + D * LOG2PI)
    return lp.reshape(-1, N, M) + logw


def accumulate_gmm(stats: HMM2Stats, x: Tensor, gamma: Tensor, comp_lp: Tensor | None,
                   covariance_type: str) -> None:
    """Add the emission statistics of frames ``x (F, D)`` with state posteriors
    ``gamma (F, N)`` and component log-densities ``comp_lp (F, N, M)`` (None when M == 1)."""
    x = x.double()
    gamma = gamma.double()
    if comp_lp is None:
        w = gamma[:, :, None]
    else:
        w = gamma[:, :, None] * torch.softmax(comp_lp, -1)
    F, N, M = w.shape
    D = x.shape[1]
    wk = w.reshape(F, N * M)
    stats.occ += wk.sum(0).reshape(N, M)
    stats.sum_x += (wk.T @ x).reshape(N, M, D)
    if covariance_type == "full":
        stats.sum_xx += torch.einsum("fk,fd,fe->kde", wk, x, x).reshape(N, M, D, D)
    else:
        stats.sum_xx += (wk.T @ (x * x)).reshape(N, M, D)


def mstep_gmm(stats: HMM2Stats, old_weights: Tensor, old_means: Tensor, old_covs: Tensor,
              covariance_type: str, floor: Tensor | None, min_occupancy: float = 0.0,
              min_component_occupancy: float = 0.0, dead_components: str = "reseed",
              perturb: float = 0.2):
    """Re-estimate mixture weights, means and covariances.

    * a state with occupancy ``< min_occupancy`` (or zero) keeps all its emission parameters;
    * a component with occupancy ``< min_component_occupancy`` (or zero) is *dead*:
      ``dead_components="keep"`` keeps its old parameters, ``"remove"`` sets its weight to 0,
      ``"reseed"`` replaces it by a split of the heaviest component of its state;
    * covariances are floored with ``floor (D,)`` (see ``robust.floor_covariances``).

    Returns ``(weights, means, covs, report)``.
    """
    from .robust import StepReport, floor_covariances, std_of

    rep = StepReport()
    N, M, D = stats.sum_x.shape
    ow, om, oc = old_weights.double(), old_means.double(), old_covs.double()
    occ = stats.occ
    state_occ = occ.sum(1)
    state_ok = (state_occ > 0) & (state_occ >= min_occupancy)
    comp_ok = (occ > 0) & (occ >= min_component_occupancy) & state_ok[:, None]
    safe = torch.where(comp_ok, occ, torch.ones_like(occ))
    mu = stats.sum_x / safe[..., None]
    if covariance_type == "full":
        cov = stats.sum_xx / safe[..., None, None] - mu[..., :, None] * mu[..., None, :]
        cov = 0.5 * (cov + cov.transpose(-1, -2))
    else:
        var = (stats.sum_xx / safe[..., None] - mu * mu).clamp_min(0)
        cov = var if covariance_type == "diag" else var.mean(-1)
    mu = torch.where(comp_ok[..., None], mu, om)
    shape = (N, M) + (1,) * (cov.dim() - 2)
    cov = torch.where(comp_ok.reshape(shape), cov, oc)
    if floor is not None:
        cov, rep.floored_variances = floor_covariances(cov, floor, covariance_type)
    # weights: within each updated state, dead components get 0 weight
    st_safe = torch.where(state_ok, state_occ, torch.ones_like(state_occ))
    w = torch.where(comp_ok, occ, torch.zeros_like(occ)) / st_safe[:, None]
    w = torch.where(state_ok[:, None], w, ow)
    rep.skipped_states = (~state_ok).nonzero().flatten().tolist()
    dead = state_ok[:, None] & ~comp_ok
    if M > 1 and bool(dead.any()):
        if dead_components == "keep":
            # dead component keeps its old mean/cov and (renormalised) old weight share
            w = torch.where(dead, ow * w.new_tensor(1.0), w)
            w = w / w.sum(1, keepdim=True)
            rep.skipped_components = int(dead.sum())
        elif dead_components == "remove":
            rep.removed_components = int(dead.sum())
        elif dead_components == "reseed":
            for n, m in dead.nonzero().tolist():
                j = int(torch.where(dead[n], torch.full_like(w[n], -1.0), w[n]).argmax())
                if w[n, j] <= 0:
                    continue
                sd = std_of(cov[n, j], covariance_type, D)
                m0 = mu[n, j].clone()
                mu[n, j] = m0 - perturb * sd
                mu[n, m] = m0 + perturb * sd
                cov[n, m] = cov[n, j]
                w[n, j] = w[n, j] / 2
                w[n, m] = w[n, j]
                rep.reseeded_components += 1
        else:
            raise ValueError(f"dead_components: expected 'reseed', 'remove' or 'keep', "
                             f"got {dead_components!r}")
    elif M == 1:
        rep.skipped_components = 0
    return w, mu, cov, rep
