"""Training of HMM2s: EM (Baum-Welch / Viterbi), gradient (ML / MMI), Lightning and Hydra glue.

``fit(model, x, lengths, ...)`` and ``fit_many(models, xs, lengths, ...)`` live in
:mod:`hmm2torch.training.em`; the Lightning modules in :mod:`hmm2torch.training.lightning`
(imported lazily so that plain EM does not import Lightning).
"""

from .em import EMConfig, FitResult, e_step, fit, fit_many, initialize, m_step
from .robust import NonFiniteError
from .stats import HMM2Stats

__all__ = ["EMConfig", "FitResult", "HMM2Stats", "NonFiniteError", "e_step", "fit", "fit_many", "initialize", "m_step"]
