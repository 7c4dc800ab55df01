"""Bad input gets a ValueError naming the argument, before any computation."""

import numpy as np
import pytest
import torch

from hmm2torch import HMM2, GaussianMixture, Topology
from oracles import random_model


@pytest.fixture(scope="module")
def model():
    return random_model(np.random.default_rng(0), 3, n_features=2)


@pytest.fixture(scope="module")
def params():
    rng = np.random.default_rng(1)
    N = 3
    return dict(
        start_probs=np.full(N, 1 / N),
        trans1=np.full((N, N), 1 / N),
        trans2=np.full((N, N, N), 1 / N),
        emission=GaussianMixture.from_params(np.ones((N, 1)), rng.normal(size=(N, 1, 2)), np.ones((N, 1, 2))),
    )


def _raises(match, fn, *a, **k):
    with pytest.raises(ValueError, match=match):
        fn(*a, **k)


X = torch.zeros(2, 5, 2, dtype=torch.float64)


@pytest.mark.parametrize("method", ["log_likelihood", "posteriors", "viterbi"])
def test_sequence_errors(model, method):
    f = getattr(model, method)
    _raises(r"^x: expected rank 3", f, torch.zeros(5, 2, dtype=torch.float64))
    _raises(r"^x: expected rank 3", f, torch.zeros(1, 2, 5, 2, dtype=torch.float64))
    _raises(r"^x: feature dimension 3", f, torch.zeros(2, 5, 3, dtype=torch.float64))
    _raises(r"^x: expected float32 or float64", f, torch.zeros(2, 5, 2, dtype=torch.int64))
    _raises(r"^x: dtype torch.float32 does not match", f, torch.zeros(2, 5, 2))
    _raises(r"^x: expected a torch.Tensor", f, np.zeros((2, 5, 2)))
    _raises(r"^x: empty", f, torch.zeros(0, 5, 2, dtype=torch.float64))
    nan = X.clone()
    nan[1, 3, 0] = float("nan")
    _raises(r"^x: contains NaN or inf in sequence 1 at frame 3", f, nan)
    inf = X.clone()
    inf[0, 0, 1] = float("inf")
    _raises(r"^x: contains NaN or inf in sequence 0 at frame 0", f, inf)
    _raises(r"^lengths: every length must be >= 1", f, X, torch.tensor([5, 0]))
    _raises(r"^lengths: every length must be >= 1", f, X, torch.tensor([-1, 5]))
    _raises(r"^lengths: a length exceeds the padded length T=5", f, X, torch.tensor([6, 5]))
    _raises(r"^lengths: expected an integer tensor", f, X, torch.tensor([5.0, 4.0]))
    _raises(r"^lengths: expected integers", f, X, [5.0, 4.5])
    _raises(r"^lengths: expected shape \(2,\)", f, X, torch.tensor([5, 4, 3]))
    _raises(r"^x: on device meta", f, torch.zeros(2, 5, 2, dtype=torch.float64, device="meta"))


def test_nan_only_in_padding_is_accepted(model):
    x = X.clone()
    x[1, 4] = float("nan")
    ll = model.log_likelihood(x, torch.tensor([5, 4]), backend="numba")
    assert torch.isfinite(ll).all()


def test_method_and_backend_names(model):
    _raises(r"^method: unknown", model.log_likelihood, X, method="fast")
    _raises(r"^backend: unknown", model.viterbi, X, backend="cuda")


def test_probability_errors(params):
    p = dict(params)
    bad = dict(p, start_probs=np.array([0.5, 0.6, -0.1]))
    _raises(r"^start_probs: probabilities must be >= 0", HMM2.from_params, **bad)
    bad = dict(p, start_probs=np.array([0.5, 0.2, 0.2]))
    _raises(r"^start_probs: must sum to 1", HMM2.from_params, **bad)
    t1 = p["trans1"].copy()
    t1[1] = [0.5, 0.5, 0.5]
    _raises(r"^trans1: row 1 sums to 1.5", HMM2.from_params, **dict(p, trans1=t1))
    t2 = p["trans2"].copy()
    t2[2, 0] = [0.2, 0.2, 0.2]
    _raises(r"^trans2: row \(2, 0\) sums to 0.6", HMM2.from_params, **dict(p, trans2=t2))
    t2 = p["trans2"].copy()
    t2[0, 0, 0] = float("nan")
    _raises(r"^trans2: contains NaN", HMM2.from_params, **dict(p, trans2=t2))
    _raises(r"^trans2: expected shape \(3, 3, 3\)", HMM2.from_params, **dict(p, trans2=np.full((3, 3), 1 / 3)))
    _raises(r"^trans1: expected shape \(3, 3\)", HMM2.from_params, **dict(p, trans1=np.full((3, 2), 0.5)))
    _raises(r"^start_probs: expected numbers", HMM2.from_params, **dict(p, start_probs=["a", "b", "c"]))
    _raises(r"^end: unknown", HMM2.from_params, **dict(p, end="stop"))
    _raises(r"^exit1: end='exit' needs", HMM2.from_params, **dict(p, end="exit"))
    _raises(r"^final_states: expected state numbers", HMM2.from_params, **dict(p, end="final", final_states=[5]))


def test_exit_rows_must_sum_with_exit(params):
    p = dict(params, end="exit", exit1=np.array([0, 0, 0.5]), exit2=np.zeros((3, 3)))
    _raises(r"^trans1: row 2 sums to 1 \(\+ exit1 0.5\)", HMM2.from_params, **p)


def test_emission_errors():
    rng = np.random.default_rng(2)
    mu = rng.normal(size=(2, 1, 2))
    _raises(
        r"^weights: rows must sum to 1", GaussianMixture.from_params, np.array([[0.5], [1.0]]), mu, np.ones((2, 1, 2))
    )
    _raises(
        r"^weights: probabilities must be >= 0",
        GaussianMixture.from_params,
        np.array([[-1.0, 2.0], [0.5, 0.5]]),
        np.zeros((2, 2, 2)),
        np.ones((2, 2, 2)),
    )
    cov = np.tile(np.eye(2), (2, 1, 1, 1))
    cov[1, 0] = [[1.0, 2.0], [2.0, 1.0]]
    _raises(
        r"^covariances: matrix \(1, 0\) is not positive definite", GaussianMixture.from_params, np.ones((2, 1)), mu, cov
    )
    cov = np.tile(np.eye(2), (2, 1, 1, 1))
    cov[0, 0, 0, 1] = 0.5
    _raises(r"^covariances: matrices must be symmetric", GaussianMixture.from_params, np.ones((2, 1)), mu, cov)
    _raises(
        r"^covariances: variances must be > 0", GaussianMixture.from_params, np.ones((2, 1)), mu, np.zeros((2, 1, 2))
    )
    _raises(
        r"^means: expected shape \(2, 1, D\)",
        GaussianMixture.from_params,
        np.ones((2, 1)),
        np.zeros((3, 1, 2)),
        np.ones((2, 1, 2)),
    )
    _raises(
        r"^means: contains NaN",
        GaussianMixture.from_params,
        np.ones((2, 1)),
        np.full((2, 1, 2), np.nan),
        np.ones((2, 1, 2)),
    )
    _raises(r"^covariance_type: unknown", GaussianMixture, 2, 1, 2, "banded")
    _raises(r"^n_components: expected a positive integer", GaussianMixture, 2, 0, 2)


def test_masks_that_forbid_every_path(params):
    em = params["emission"]
    n = 3
    no_start = Topology.from_masks(torch.zeros(n, dtype=torch.bool), torch.ones(n, n), torch.ones(n, n, n))
    _raises(r"^topology: the start mask forbids every state", HMM2, n, em, topology=no_start)
    # final state 2 unreachable: the chain can never leave state 0
    stuck = Topology.from_masks(
        torch.tensor([1, 0, 0]),
        torch.eye(n),
        torch.eye(n)[None].expand(n, n, n) * torch.eye(n)[:, :, None],
        final_mask=torch.tensor([0, 0, 1]),
    )
    _raises(r"^topology: no final state can be reached", HMM2, n, em, topology=stuck, end="final")
    _raises(r"^topology: unknown 'ring'", HMM2, n, em, topology="ring")
    _raises(r"^emission: has 3 states, the model 4", HMM2, 4, em)
    _raises(r"^end: unknown", HMM2, n, em, end="maybe")


def test_reachable_row_summing_to_zero_is_refused(params):
    t2 = params["trans2"].copy()
    t2[0, 1] = 0.0
    _raises(r"^trans2: row \(0, 1\) sums to 0", HMM2.from_params, **dict(params, trans2=t2))


def test_argument_types_are_refused_by_name():
    """compile_network's grammar_scale / entry_penalty, from_params's atol / final_states / a
    repeated sparse triple, EM's seed: a ValueError naming the argument, never a TypeError."""
    import torch

    from hmm2torch import HMM2, GaussianMixture
    from hmm2torch.recognition.grammar import parse_grammar
    from hmm2torch.recognition.network import compile_network
    from hmm2torch.training.em import EMConfig

    em = GaussianMixture.from_params(torch.ones(2, 1), torch.zeros(2, 1, 1), torch.ones(2, 1, 1, 1))
    start, t1 = torch.tensor([1.0, 0.0]), torch.tensor([[0.5, 0.5], [0.0, 1.0]])
    t2 = t1.expand(2, 2, 2).clone()
    for kw, name in ((dict(atol="x"), "atol"), (dict(atol=float("nan")), "atol"), (dict(final_states=2), "final")):
        with pytest.raises(ValueError, match=name):
            HMM2.from_params(start, t1, t2, em, end="final", **kw)
    triples = torch.tensor([[0, 0, 0], [0, 0, 1], [0, 0, 1], [0, 1, 1], [1, 1, 1]])
    with pytest.raises(ValueError, match="more than once"):
        HMM2.from_params(start, t1, (triples, torch.tensor([0.5, 0.25, 0.25, 1.0, 1.0])), em)
    with pytest.raises(ValueError, match="seed"):
        EMConfig(seed=None)
    from hmm2torch.training.build import build_emission, build_model

    model = build_model(build_emission(2, 1, 1, "diag", seed=0), 2, end="exit")
    grammar = parse_grammar("a+", models=["a"])
    for kw, name in (
        (dict(grammar_scale="2"), "grammar_scale"),
        (dict(grammar_scale=float("inf")), "grammar_scale"),
        (dict(entry_penalty=float("nan")), "entry_penalty"),
        (dict(entry_penalty={"a": float("nan")}), "entry_penalty"),
    ):
        with pytest.raises(ValueError, match=name):
            compile_network(grammar, {"a": model}, **kw)
    compile_network(grammar, {"a": model}, grammar_scale=2, entry_penalty=-1.0)  # sound values still pass
