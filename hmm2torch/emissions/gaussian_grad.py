"""The gradient of Gaussian-mixture log-densities from weighted sufficient statistics.

For ``log b_n(x) = logsumexp_m [log w_nm + log N(x; mu_nm, Sigma_nm)]`` and any incoming
gradient ``G (F, N)``, the gradient with respect to the mixture's parameters is that of

    sum_nm S0_nm (log w_nm - log|L_nm| - D/2 log 2 pi) - 1/2 tr(Sigma_nm^-1 M2_nm),
    M2 = S2 - mu S1^T - S1 mu^T + S0 mu mu^T,

with the frames entering only through the weighted statistics ``S0 = sum_f W_fnm``,
``S1 = sum_f W_fnm x_f`` and ``S2 = sum_f W_fnm x_f x_f^T`` (diagonal for diagonal and
spherical covariances), ``W_fnm = G_fn r_fnm`` and ``r`` the component responsibilities
within each state: one pass over the frames (``density_kernels.mixture_moments``, reading the
frames, the incoming gradient and the responsibilities as they are), then the closed-form derivatives of that expression (numpy, the parameters'
size): d/dmu = Sigma^-1 (S1 - S0 mu), d/dL = tril(Sigma^-1 M2 L^-T) - S0 diag(L)^-1 (through the
log-diagonal), d/dlog_var = (inv_var M2_dd - S0) / 2, d/dlogits = S0 - w sum_m S0. The forward is the fused CPU density kernel
(``density_kernels.mixture_log_densities``), which gives the responsibilities in the same
pass. Used by
``GaussianMixture.log_prob`` when a gradient is recorded through the parameters only (not
through ``x``) on the CPU with numba; everything else takes plain autograd.
"""

from __future__ import annotations

import numpy as np
import torch

from .. import density_kernels

_DOUBLE_BACKWARD = (
    "GaussianMixture.log_prob: double backward (create_graph=True) through the fused density "
    "gradient is not supported; pass x with requires_grad=True (plain autograd) for higher-order derivatives"
)


def applies(emission, x: torch.Tensor) -> bool:
    """Whether ``mixture_log_prob`` serves ``emission.log_prob(x)``: numba, CPU tensors of
    float32 / float64, finite means and covariance parameters, a gradient recorded through the
    parameters but not through ``x``."""
    if not density_kernels.HAVE_NUMBA or x.device.type != "cpu" or not torch.is_grad_enabled() or x.requires_grad:
        return False
    if x.dtype not in (torch.float32, torch.float64) or not any(p.requires_grad for p in emission.parameters()):
        return False
    # numpy: a torch reduction would enter a parallel region for these few values
    return all(np.isfinite(p.detach().numpy()).all() for p in (emission.means, _covariance_parameter(emission)))


def _covariance_parameter(emission) -> torch.Tensor:
    return emission.scale_tril_raw if emission.covariance_type == "full" else emission.log_var


class _MixtureLogProb(torch.autograd.Function):
    @staticmethod
    def forward(ctx, flat, weight_logits, means, cov_param, emission):
        M = emission.n_components
        cov_kw = (
            {"cholesky_log_diag": cov_param} if emission.covariance_type == "full" else {"log_variances": cov_param}
        )
        # the fused kernel: log-densities (F, N) and, with several components, their
        # responsibilities (F, N, M) float64 from the same pass
        log_prob, resp = density_kernels.mixture_log_densities(
            flat, weight_logits, means, responsibilities=M > 1, **cov_kw
        )
        ctx.emission = emission
        ctx.save_for_backward(flat, flat.new_zeros(0) if resp is None else resp, weight_logits, means, cov_param)
        return log_prob

    @staticmethod
    def backward(ctx, grad_out):
        if torch.is_grad_enabled():
            raise RuntimeError(_DOUBLE_BACKWARD)
        flat, resp, weight_logits, means, cov_param = ctx.saved_tensors
        em = ctx.emission
        N, M, D = em.n_states, em.n_components, em.n_features
        K = N * M
        # numpy throughout: the parameter-sized algebra is a few dozen tiny operations, each
        # of which would cost a parallel-region wake-up as a torch op
        x = flat.numpy()
        np_dt = x.dtype
        G = grad_out.reshape(-1, N).numpy()
        mu = means.detach().double().numpy().reshape(K, D)
        # statistics about the mean of the means (against cancellation), in x's dtype
        # (float32 doubles the SIMD width); the same rounded center enters the algebra below
        center_dt = mu.mean(0).astype(np_dt)
        center = center_dt.astype(np.float64)
        full = em.covariance_type == "full"
        S0, S1, S2 = density_kernels.mixture_statistics(x, G, resp.numpy() if M > 1 else None, full, center_dt)
        logits = weight_logits.detach().double().numpy().reshape(K // M, M)
        w = np.exp(logits - logits.max(-1, keepdims=True))
        w /= w.sum(-1, keepdims=True)
        s0 = S0.reshape(N, M)
        g_w = s0 - w * s0.sum(-1, keepdims=True)
        m = mu - center
        raw = cov_param.detach().double().numpy()
        if full:
            raw = raw.reshape(K, D, D)
            diag = np.arange(D)
            L = np.tril(raw, -1)
            L[:, diag, diag] = np.exp(raw[:, diag, diag])
            U = np.linalg.inv(L)  # L^-1, lower triangular
            A = np.swapaxes(U, 1, 2) @ U  # Sigma^-1
            cross = m[:, :, None] * S1[:, None, :]
            M2 = S2 - cross - np.swapaxes(cross, 1, 2) + S0[:, None, None] * (m[:, :, None] * m[:, None, :])
            g_mu = np.einsum("kde,ke->kd", A, S1 - S0[:, None] * m)
            g_L = np.tril(A @ M2 @ np.swapaxes(U, 1, 2))  # d/dL of -1/2 tr(Sigma^-1 M2)
            g_cov = g_L
            g_cov[:, diag, diag] = g_L[:, diag, diag] * L[:, diag, diag] - S0[:, None]  # through exp, -S0 log|L|
        else:
            S2 = S2[..., 0]
            lv = raw.reshape(K, -1)  # (K, D) diagonal or (K, 1) spherical
            inv = np.exp(-lv)
            second = S2 - 2.0 * m * S1 + S0[:, None] * m * m  # (K, D)
            g_mu = inv * (S1 - S0[:, None] * m)
            if lv.shape[1] == D:
                g_cov = 0.5 * (inv * second - S0[:, None])
            else:
                g_cov = 0.5 * (inv[:, 0] * second.sum(-1) - D * S0)
        out = []
        for g, t in zip((g_w, g_mu, g_cov), (weight_logits, means, cov_param)):
            out.append(torch.from_numpy(np.ascontiguousarray(g)).reshape(t.shape).to(t.dtype))
        return None, out[0], out[1], out[2], None


def mixture_log_prob(emission, x: torch.Tensor) -> torch.Tensor:
    """x (..., D) -> (..., N) log b_n(x), differentiable in the mixture's parameters (not in
    x) through the statistics above."""
    lead = x.shape[:-1]
    flat = x.reshape(-1, emission.n_features)
    out = _MixtureLogProb.apply(flat, emission.weight_logits, emission.means, _covariance_parameter(emission), emission)
    return out.reshape(*lead, emission.n_states)
