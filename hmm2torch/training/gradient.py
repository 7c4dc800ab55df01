"""Gradient training of HMM2s.

The models' parameters are already unconstrained (masked transition logits, mixture-weight
logits, means, log-variances / Cholesky factors with log-diagonal), so any torch optimizer
applies. Objectives over a set of class models ``lambda_1..lambda_C``:

* ``ml``  - maximum likelihood: ``sum_b log p(x_b | lambda_{y_b})``;
* ``mmi`` - conditional maximum likelihood / MMI: ``sum_b log P(y_b | x_b)`` with
  ``P(c | x) = p(x | lambda_c) pi_c / sum_c' p(x | lambda_c') pi_c'``, which (unlike
  Baum-Welch) pushes the models apart.
"""

from __future__ import annotations

from typing import Sequence

import torch
from torch import Tensor

OBJECTIVES = ("ml", "mmi")


def check_optimizer(name: str):
    cls = _optimizer_class(name)
    if cls is None:
        raise ValueError(f"optimizer: unknown torch optimizer {name!r}")
    return cls


def _optimizer_class(name: str):
    if not isinstance(name, str):
        return None
    for k in dir(torch.optim):
        obj = getattr(torch.optim, k)
        if k.lower() == name.lower() and isinstance(obj, type) and issubclass(obj, torch.optim.Optimizer):
            return obj
    return None


def make_optimizer(name: str, params, lr: float = 0.05, weight_decay: float = 0.0, **kw):
    cls = check_optimizer(name)
    return cls([p for p in params if p.requires_grad], lr=lr, weight_decay=weight_decay, **kw)


def class_log_likelihoods(models: Sequence, x: Tensor, lengths: Tensor, missing: str = "error") -> Tensor:
    """(C, B) log p(x_b | lambda_c), differentiable (``HMM2.log_likelihood``: one fused
    forward-backward per model, the gradient from its posteriors); ``missing``: its policy."""
    return torch.stack([m.log_likelihood(x.to(m.dtype), lengths, missing=missing) for m in models])


def objective_terms(
    models: Sequence,
    x: Tensor,
    lengths: Tensor,
    labels: Tensor,
    need_all: bool = True,
    log_priors: Tensor | None = None,
    missing: str = "error",
) -> dict:
    """``ml``: summed log-likelihood of each sequence under its own class model; ``mmi``:
    summed log-posterior of the right class; ``accuracy`` of the MAP class."""
    labels = labels.long()
    if need_all:
        ll = class_log_likelihoods(models, x, lengths, missing)  # (C, B)
        own = ll.gather(0, labels[None]).squeeze(0)
        lp = ll if log_priors is None else ll + log_priors.to(ll)[:, None]
        post = lp.gather(0, labels[None]).squeeze(0) - torch.logsumexp(lp, 0)
        acc = (lp.argmax(0) == labels).double().mean()
        return {"ml": own.sum(), "mmi": post.sum(), "accuracy": acc}
    total = x.new_zeros((), dtype=torch.float64)
    for c, m in enumerate(models):
        sel = labels == c
        if bool(sel.any()):
            ln = lengths[sel]
            total = total + m.log_likelihood(x[sel][:, : int(ln.max())].to(m.dtype), ln, missing=missing).sum()
    return {"ml": total}


def fit_gradient(
    models: Sequence,
    x: Tensor,
    lengths: Tensor,
    labels: Tensor | None = None,
    *,
    objective: str = "ml",
    optimizer: str = "adam",
    lr: float = 0.05,
    n_steps: int = 100,
    ml_weight: float | None = None,
    tol: float = 0.0,
    missing: str = "error",
) -> list:
    """Full-batch gradient training; returns the objective (per frame / per sequence) per step.
    ``missing="marginalise"``: NaN readings integrated out of the log-likelihoods."""
    if objective not in OBJECTIVES:
        raise ValueError(f"objective: expected one of {OBJECTIVES}, got {objective!r}")
    if not isinstance(n_steps, int) or n_steps <= 0:
        raise ValueError(f"n_steps: expected a positive integer, got {n_steps!r}")
    labels = torch.zeros(x.shape[0], dtype=torch.long) if labels is None else labels.long()
    lengths = torch.as_tensor(lengths).long()
    params = [p for m in models for p in m.parameters()]
    opt = make_optimizer(optimizer, params, lr=lr)
    w_ml = (1.0 if objective == "ml" else 0.0) if ml_weight is None else ml_weight
    frames = float(lengths.sum())
    history = []
    for _ in range(n_steps):
        opt.zero_grad()
        terms = objective_terms(models, x, lengths, labels, need_all=objective == "mmi", missing=missing)
        loss = -w_ml * terms["ml"] / frames
        if objective == "mmi":
            loss = loss - terms["mmi"] / x.shape[0]
        if not torch.isfinite(loss):
            from .robust import NonFiniteError

            raise NonFiniteError("gradient training: objective became non-finite")
        loss.backward()
        opt.step()
        history.append(-float(loss.detach()))
        if tol > 0 and len(history) > 1 and abs(history[-1] - history[-2]) < tol:
            break
    return history
