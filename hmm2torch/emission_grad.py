"""The gradient of Gaussian-mixture log-densities from weighted sufficient statistics.

For ``log b_n(x) = logsumexp_m [log w_nm + log N(x; mu_nm, Sigma_nm)]`` and any incoming
gradient ``G (F, N)``, the gradient with respect to the mixture's parameters is that of

    sum_nm S0_nm (log w_nm - log|L_nm| - D/2 log 2 pi) - 1/2 tr(Sigma_nm^-1 M2_nm),
    M2 = S2 - mu S1^T - S1 mu^T + S0 mu mu^T,

with the frames entering only through the weighted statistics ``S0 = sum_f W_fnm``,
``S1 = sum_f W_fnm x_f`` and ``S2 = sum_f W_fnm x_f x_f^T`` (diagonal for diagonal and
spherical covariances), ``W_fnm = G_fn r_fnm`` and ``r`` the component responsibilities
within each state: one pass over the frames (``kernels.weighted_moments``, as an E-step's
accumulation), then autograd through a graph of the parameters' size. The forward is the fused CPU density kernel. Used by
``GaussianMixture.log_prob`` when a gradient is recorded through the parameters only (not
through ``x``) on the CPU with numba; everything else takes plain autograd.
"""

from __future__ import annotations

import numpy as np
import torch

from . import kernels
from .constants import LOG_2PI

_DOUBLE_BACKWARD = (
    "GaussianMixture.log_prob: double backward (create_graph=True) through the fused density "
    "gradient is not supported; pass x with requires_grad=True (plain autograd) for higher-order derivatives"
)


def applies(emission, x: torch.Tensor) -> bool:
    """Whether ``mixture_log_prob`` serves ``emission.log_prob(x)``: numba, CPU tensors, a
    gradient recorded through the parameters but not through ``x``."""
    if not kernels.HAVE_NUMBA or x.device.type != "cpu" or not torch.is_grad_enabled() or x.requires_grad:
        return False
    return any(p.requires_grad for p in emission.parameters())


def _covariance_parameter(emission) -> torch.Tensor:
    return emission.scale_tril_raw if emission.covariance_type == "full" else emission.log_var


class _MixtureLogProb(torch.autograd.Function):
    @staticmethod
    def forward(ctx, flat, weight_logits, means, cov_param, emission):
        N, M = emission.n_states, emission.n_components
        comp = emission._component_log_prob_kernel(flat)  # (F, N*M), no graph
        ctx.emission = emission
        if M == 1:
            ctx.save_for_backward(flat, flat.new_zeros(0), weight_logits, means, cov_param)
            return comp.to(flat.dtype)
        ctx.save_for_backward(flat, comp, weight_logits, means, cov_param)
        return torch.logsumexp(comp.reshape(-1, N, M), -1).to(flat.dtype)

    @staticmethod
    def backward(ctx, grad_out):
        if torch.is_grad_enabled():
            raise RuntimeError(_DOUBLE_BACKWARD)
        flat, comp, weight_logits, means, cov_param = ctx.saved_tensors
        em = ctx.emission
        N, M, D = em.n_states, em.n_components, em.n_features
        K = N * M
        G = grad_out.reshape(-1, N).double()
        if M == 1:
            W = G
        else:
            W = (G[:, :, None] * torch.softmax(comp.reshape(-1, N, M).double(), -1)).reshape(-1, K)
        mu = means.detach().double().reshape(K, D)
        center = mu.mean(0)  # statistics about the mean of the means, against cancellation
        xc = flat.double() - center
        full = em.covariance_type == "full"
        S0 = xc.new_zeros(K)
        S1 = xc.new_zeros(K, D)
        S2 = xc.new_zeros(K, D, D if full else 1)
        F = xc.shape[0]
        work = float(F) * K * D * (D if full else 1)
        n_parts = max(1, min(16, F // 2048))
        moments = kernels.launch(kernels.weighted_moments, work, n_parts)
        # the frames and weights in x's dtype (float32 doubles the SIMD width), sums in float64
        np_dt = flat.numpy().dtype
        xt = np.ascontiguousarray(xc.numpy().T, dtype=np_dt)
        wt = np.ascontiguousarray(W.numpy().T, dtype=np_dt)
        moments(xt, wt, n_parts, full, S0.numpy(), S1.numpy(), S2.numpy())
        if not full:
            S2 = S2[..., 0]
        leaves = [t.detach().double().requires_grad_(True) for t in (weight_logits, means, cov_param)]
        with torch.enable_grad():
            logits, mean_p, cov_p = leaves
            log_w = torch.log_softmax(logits, -1).reshape(K)
            m = mean_p.reshape(K, D) - center
            if full:
                raw = cov_p.reshape(K, D, D)
                L = torch.tril(raw, -1) + torch.diag_embed(torch.exp(torch.diagonal(raw, dim1=-2, dim2=-1)))
                eye = torch.eye(D, dtype=L.dtype).expand_as(L)
                U = torch.linalg.solve_triangular(L, eye, upper=False)  # L^-1
                cross = m[:, :, None] * S1[:, None, :]
                M2 = S2 - cross - cross.transpose(1, 2) + S0[:, None, None] * (m[:, :, None] * m[:, None, :])
                quad = ((U @ M2) * U).sum((1, 2))  # tr(U M2 U^T)
                logdet = torch.diagonal(raw, dim1=-2, dim2=-1).sum(-1)
            else:
                lv = cov_p.reshape(K, -1)  # (K, D) diagonal or (K, 1) spherical
                second = S2 - 2.0 * m * S1 + S0[:, None] * m * m  # (K, D)
                quad = (torch.exp(-lv) * second).sum(-1)
                logdet = 0.5 * (lv.sum(-1) if lv.shape[1] == D else D * lv[:, 0])
            value = (S0 * (log_w - logdet - 0.5 * D * LOG_2PI)).sum() - 0.5 * quad.sum()
            grads = torch.autograd.grad(value, leaves)
        g_w, g_mu, g_cov = (g.to(t.dtype) for g, t in zip(grads, (weight_logits, means, cov_param)))
        return None, g_w, g_mu, g_cov, None


def mixture_log_prob(emission, x: torch.Tensor) -> torch.Tensor:
    """x (..., D) -> (..., N) log b_n(x), differentiable in the mixture's parameters (not in
    x) through the statistics above."""
    lead = x.shape[:-1]
    flat = x.reshape(-1, emission.n_features)
    out = _MixtureLogProb.apply(flat, emission.weight_logits, emission.means, _covariance_parameter(emission), emission)
    return out.reshape(*lead, emission.n_states)
