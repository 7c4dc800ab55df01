"""Log-densities of a Gaussian mixture's components: the fused CPU kernels (numba, no gradient)
and the torch path (any device, differentiable), both ``(F, D) -> log c_nm + log N(x; mu_nm,
Sigma_nm)``, of a :class:`~hmm2torch.emissions.gaussian.GaussianMixture` ``mixture``."""

from __future__ import annotations

import numpy as np
import torch
from torch import nn

from .. import kernels
from ..constants import LOG_2PI

_CHUNK_ELEMENTS = 1 << 24  # frames are processed in chunks of at most this many F*N*M*D values
_LANES_MAX_D = 32  # up to this dimension full covariances take the fused kernel (frames
# as the SIMD axis, one parallel region); above it chunked BLAS + the
# norm kernel
_MATMUL_FRAMES = 2048  # frames per BLAS chunk on the CPU kernel path


@torch.no_grad()
def component_log_prob_kernel(mixture: nn.Module, flat: torch.Tensor) -> torch.Tensor:
    """Fused CPU kernels: (F, D) -> (F, N*M) in x's dtype (float64 sums for the diagonal
    and BLAS paths; full covariances up to _LANES_MAX_D dimensions vectorise over frames,
    in x's dtype after centring)."""
    N, M, D = mixture.n_states, mixture.n_components, mixture.n_features
    C = N * M
    dt = flat.numpy().dtype
    const = -0.5 * D * LOG_2PI
    # the small parameter transforms in numpy: torch's tril / log_softmax enter a parallel
    # region even for a few values, which costs a scheduler slice on a loaded machine
    logits = mixture.weight_logits.detach().double().numpy()
    log_w = logits - logits.max(-1, keepdims=True)
    log_w = torch.from_numpy((log_w - np.log(np.exp(log_w).sum(-1, keepdims=True))).reshape(C))
    if mixture.covariance_type == "full":
        # z = L^-1 (x - c) - L^-1 (mu - c), centred on the mean of the means against
        # cancellation in float32
        raw = mixture.scale_tril_raw.detach().double().numpy().reshape(C, D, D)
        diag = np.arange(D)
        L = np.tril(raw, -1)
        L[:, diag, diag] = np.exp(raw[:, diag, diag])
        L = torch.from_numpy(L)
        eye = torch.eye(D, dtype=torch.float64).expand_as(L)
        U = torch.linalg.solve_triangular(L, eye, upper=False)
        mu = mixture.means.double().reshape(C, D)
        center = mu.mean(0)
        Umu = (U @ (mu - center)[..., None]).squeeze(-1)
        logdet = torch.diagonal(mixture.scale_tril_raw.double(), dim1=-2, dim2=-1).sum(-1).reshape(C)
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
        lv = mixture.log_var.double()
        if mixture.covariance_type == "spherical":
            logdet = 0.5 * D * lv
            lv = lv[..., None].expand(N, M, D)
        else:
            logdet = 0.5 * lv.sum(-1)
        out = np.empty((flat.shape[0], C), dtype=dt)
        diag = kernels.launch(kernels.gaussian_diag_logprob, flat.shape[0] * C * D, flat.shape[0])
        diag(
            np.ascontiguousarray(flat.numpy()),
            np.ascontiguousarray(mixture.means.double().reshape(C, D).numpy()),
            np.ascontiguousarray(torch.exp(-lv).reshape(C, D).numpy()),
            (log_w - logdet.reshape(C) + const).numpy(),
            out,
        )
    return torch.from_numpy(out)


def component_log_prob_torch(mixture: nn.Module, flat: torch.Tensor) -> torch.Tensor:
    """Torch (any device, differentiable): (F, D) -> (F, N, M) in x's dtype, frames in chunks of
    at most _CHUNK_ELEMENTS values."""
    N, M, D = mixture.n_states, mixture.n_components, mixture.n_features
    F = flat.shape[0]
    chunk = max(1, _CHUNK_ELEMENTS // max(1, N * M * D))
    const = -0.5 * D * LOG_2PI
    dt = flat.dtype  # evaluated in x's dtype (e.g. float64 for EM)
    means = mixture.means.to(dt)
    if mixture.covariance_type == "full":
        L = mixture.scale_tril().to(dt)  # (N, M, D, D)
        eye = torch.eye(D, dtype=L.dtype, device=L.device).expand_as(L)
        U = torch.linalg.solve_triangular(L, eye, upper=False)  # L^{-1}
        Umu = (U @ means[..., None]).squeeze(-1)  # (N, M, D)
        Wt = U.reshape(N * M * D, D).transpose(0, 1)  # (D, NMD)
        logdet = torch.diagonal(mixture.scale_tril_raw.to(dt), dim1=-2, dim2=-1).sum(-1)
        ones = torch.ones(D, 1, dtype=flat.dtype, device=flat.device)
        outs = []
        for s in range(0, F, chunk):
            z = (flat[s : s + chunk] @ Wt).reshape(-1, N * M, D) - Umu.reshape(N * M, D)
            outs.append(-0.5 * ((z * z) @ ones).reshape(-1, N, M))
        quad = torch.cat(outs, 0) if outs else flat.new_zeros(0, N, M)
        comp = quad - logdet + const
    else:
        log_var = mixture.log_var.to(dt)
        var = torch.exp(log_var)
        if mixture.covariance_type == "spherical":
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
    comp = comp + mixture.log_weights.to(dt)
    return comp
