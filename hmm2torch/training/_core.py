"""The single place where training touches the inference core (``HMM2``, ``GaussianMixture``,
``inference``): parameter views in float64, writing parameters back, E-step posteriors."""
from __future__ import annotations

import torch
from torch import Tensor

from .. import inference
from ..inference import HMM2Params


def hmm2_class():
    from ..model import HMM2
    return HMM2


def check_data(model, x, lengths) -> None:
    from ..validation import check_sequences
    check_sequences(x, lengths, model.emission.n_features, model.dtype, model.device)


def default_lengths(x: Tensor, lengths) -> Tensor:
    if lengths is None:
        return torch.full((x.shape[0],), x.shape[1], dtype=torch.long)
    return torch.as_tensor(lengths).long().cpu()


def emission_params(model) -> dict:
    em = model.emission
    return {"weights": em.weights.detach().double().cpu(),
            "means": em.means.detach().double().cpu(),
            "covs": em.covariances.detach().double().cpu(),
            "covariance_type": em.covariance_type}


def transition_params(model) -> dict:
    out = {"start_probs": model.start_probs.double().cpu(), "trans1": model.trans1.double().cpu(),
           "trans2": model.trans2.double().cpu()}
    if model.end == "exit":
        out["exit1"] = model.exit1.double().cpu()
        e2 = model.exit2.double().cpu()
        out["exit2"] = torch.where(torch.isfinite(e2), e2, torch.zeros_like(e2))
    return out


def set_transitions(model, start_probs=None, trans1=None, trans2=None, exit1=None, exit2=None):
    kw = dict(start_probs=start_probs, trans1=trans1, trans2=trans2)
    if model.end == "exit":
        kw.update(exit1=exit1, exit2=exit2)
    model.set_params(**kw)


def set_emission(model, weights, means, covariances) -> None:
    w = weights / weights.sum(-1, keepdim=True)
    model.emission.set_params(w, means, covariances)


def replace_emission(model, weights, means, covariances) -> None:
    """Swap in a mixture with a different number of components (mixture splitting)."""
    from ..emissions import GaussianMixture
    old = model.emission
    w = weights / weights.sum(-1, keepdim=True)
    model.emission = GaussianMixture.from_params(w, means, covariances,
                                                 covariance_type=old.covariance_type,
                                                 dtype=old.dtype, device=old.means.device)


def snapshot(model) -> dict:
    return {"state": {k: v.detach().clone() for k, v in model.state_dict().items()},
            "emission": model.emission}


def restore(model, snap: dict) -> None:
    if snap["emission"] is not model.emission:
        model.emission = snap["emission"]
    model.load_state_dict(snap["state"])


def _params64(model) -> HMM2Params:
    p = model.log_params()
    return HMM2Params(*[t.detach().double() for t in p[:5]], p.structure)


def log_obs64(model, x: Tensor, lengths: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Float64 emission log-densities ``(B, T, N)`` (0 at padding), the valid frames and their
    per-component log-densities ``(F, N, M)``."""
    B, T, D = x.shape
    mask = torch.arange(T)[None, :] < lengths[:, None]
    frames = x[mask.to(x.device)].double().cpu()
    with torch.no_grad():
        comp = model.emission.component_log_prob(frames).double()
    lp = torch.logsumexp(comp, -1) if comp.shape[-1] > 1 else comp[..., 0]
    out = torch.zeros(B, T, lp.shape[-1], dtype=torch.float64)
    out[mask] = lp
    return out, frames, comp


def posteriors(model, x: Tensor, lengths: Tensor) -> dict:
    """E-step quantities in float64: start, trans1, trans2 (dense), end1, end2 counts per
    sequence, gamma (B, T, N), log_lik (B,), the frames and component log-densities."""
    lo, frames, comp = log_obs64(model, x, lengths)
    post = inference.posteriors(_params64(model), lo, lengths)
    return {"start": post.start_counts, "trans1": post.trans1_counts,
            "trans2": post.trans2_counts, "end1": post.end1_counts, "end2": post.end2_counts,
            "gamma": post.state_posteriors, "log_lik": post.log_lik, "frames": frames,
            "comp": comp}


def viterbi(model, x: Tensor, lengths: Tensor) -> tuple[Tensor, Tensor]:
    lo, _, _ = log_obs64(model, x, lengths)
    v = inference.viterbi(_params64(model), lo, lengths)
    return v.states, v.log_prob


def log_likelihood64(model, x: Tensor, lengths: Tensor) -> Tensor:
    lo, _, _ = log_obs64(model, x, lengths)
    return inference.log_likelihood(_params64(model), lo, lengths)
