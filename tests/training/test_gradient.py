import torch

from hmm2torch.training.build import build_emission, build_model
from hmm2torch.training.data import known_hmm2, sample_padded
from hmm2torch.training.gradient import fit_gradient, objective_terms


def _data():
    xs, ls, ys = [], [], []
    for c in range(2):
        t = known_hmm2(2, 2, 1, "left_right", seed=200 + c, separation=1.0)
        x, ln = sample_padded(t, 8, 8, 12, seed=210 + c)
        xs.append(x)
        ls.append(ln)
        ys.append(torch.full((8,), c))
    return torch.cat(xs), torch.cat(ls), torch.cat(ys)


def _models(x, ln, y):
    ms = [build_model(build_emission(2, 2, 1, "full", seed=c), 2) for c in range(2)]
    for c, m in enumerate(ms):
        m.fit(x[y == c], ln[y == c], n_iter=2, tol=0.0)
    return ms


def test_ml_gradient_training_increases_likelihood():
    x, ln, y = _data()
    ms = _models(x, ln, y)
    zeros = [m.trans2 == 0 for m in ms]
    hist = fit_gradient(ms, x, ln, y, objective="ml", optimizer="adam", lr=0.02, n_steps=15)
    assert hist[-1] > hist[0]
    for m, z in zip(ms, zeros):
        assert all(torch.isfinite(p).all() for p in m.parameters())
        assert z.any() and (m.trans2[z] == 0).all()  # structural zeros stay zero


def test_mmi_increases_class_posterior():
    x, ln, y = _data()
    ms = _models(x, ln, y)
    with torch.no_grad():
        before = float(objective_terms(ms, x, ln, y)["mmi"])
    hist = fit_gradient(ms, x, ln, y, objective="mmi", optimizer="adam", lr=0.02, n_steps=15)
    with torch.no_grad():
        after = float(objective_terms(ms, x, ln, y)["mmi"])
    assert after > before and hist[-1] > hist[0]
