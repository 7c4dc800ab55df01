"""Connected recognition: Viterbi through a compiled network, states -> labelled segments; or
the maximum-posterior-marginal labelling (per frame, the label of largest posterior)."""

from __future__ import annotations

from typing import NamedTuple, Sequence

import torch
from torch import Tensor

from .. import inference
from ..inference import HMM2Params
from .network import Network

__all__ = [
    "RecognizedSegment",
    "Recognition",
    "recognize",
    "recognize_run",
    "recognize_marginal",
    "label_posteriors",
    "beam_viterbi",
    "path_increments",
    "states_to_segments",
]

NEG_INF = float("-inf")


class RecognizedSegment(NamedTuple):
    """A recognised feature: half-open frame interval ``[start, end)``, the path's log-score
    over its frames (emissions + transitions into them, decoding weights), grammar node."""

    label: str
    start: int
    end: int
    score: float
    node: int


class Recognition(NamedTuple):
    """segments: one list per run; states (B, T) composite states (-1 padding); log_prob (B,)."""

    segments: list[list[RecognizedSegment]]
    states: Tensor
    log_prob: Tensor


def beam_viterbi(
    params: HMM2Params, log_obs: Tensor, lengths: Tensor, beam: float | None = None
) -> inference.ViterbiResult:
    """Viterbi over the sparse pair chart in torch ops (CPU or GPU), with optional beam pruning:
    at every frame, pairs scoring below ``best - beam`` are dropped. log_obs (B, T, N),
    lengths (B,) -> states (B, T) (-1 padding), log_prob (B,). ``beam=None`` is exact."""
    if beam is not None and not beam > 0:
        raise ValueError(f"beam: must be > 0 or None, got {beam}")
    B, T, N = log_obs.shape
    dev = log_obs.device
    s = params.structure.to(dev) if params.structure.pairs.device != dev else params.structure
    pi, pj = s.pairs[:, 0], s.pairs[:, 1]
    src, dst = s.src, s.dst
    P, K = s.n_pairs, s.n_triples
    lengths = lengths.to(dev)
    alpha0 = params.log_start + log_obs[:, 0]
    rows = torch.arange(B, device=dev)
    states = torch.full((B, T), -1, dtype=torch.long, device=dev)
    score1 = (alpha0 + params.log_end1).max(1)
    if T == 1:
        states[:, 0] = score1.indices
        return inference.ViterbiResult(states, score1.values)
    chart = alpha0[:, pi] + params.log_trans1[pi, pj] + log_obs[:, 1, pj]
    end2 = params.log_end2[pi, pj]
    final = torch.full((B, P), NEG_INF, dtype=chart.dtype, device=dev)
    final = torch.where((lengths == 2)[:, None], chart + end2, final)
    bps = []
    kidx = torch.arange(K, device=dev)
    dst_b = dst.expand(B, K)
    for t in range(2, T):
        if beam is not None:
            best = chart.amax(1, keepdim=True)
            chart = torch.where(chart < best - beam, torch.full_like(chart, NEG_INF), chart)
        cand = chart[:, src] + params.log_trans2
        vals = torch.full((B, P), NEG_INF, dtype=chart.dtype, device=dev).scatter_reduce(1, dst_b, cand, "amax")
        hit = (cand == vals[:, dst]) & torch.isfinite(cand)
        bp = torch.full((B, P), K, dtype=torch.long, device=dev).scatter_reduce(
            1, dst_b, torch.where(hit, kidx.expand(B, K), torch.full_like(dst_b, K)), "amin"
        )
        bps.append(bp)
        chart = vals + log_obs[:, t, pj]
        final = torch.where((lengths == t + 1)[:, None], chart + end2, final)
    best = final.max(1)
    cur = best.indices  # (B,) pair at the last frame
    last = (lengths - 1).clamp(min=1)
    states[rows, last] = pj[cur]
    states[rows, last - 1] = pi[cur]
    for t in range(T - 1, 1, -1):
        active = t <= lengths - 1
        if not bool(active.any()):
            continue
        k = bps[t - 2][rows, cur]
        ok = active & (k < K)
        prev = torch.where(ok, src[k.clamp(max=K - 1)], cur)
        cur = torch.where(ok, prev, cur)
        states[rows[ok], t - 2] = pi[cur[ok]]
    one = lengths == 1
    states[one, 0] = score1.indices[one]
    log_prob = torch.where(one, score1.values, best.values)
    mask = torch.arange(T, device=dev)[None, :] >= lengths[:, None]
    states[mask] = -1
    states[~torch.isfinite(log_prob)] = -1
    return inference.ViterbiResult(states, log_prob)


def path_increments(params: HMM2Params, log_obs: Tensor, path: Tensor) -> Tensor:
    """Per-frame log-score of one path: path (T,) long, log_obs (T, N) -> (T,) (the end weight
    is added to the last frame)."""
    T = path.shape[0]
    s = params.structure
    N = s.n_states
    inc = log_obs[torch.arange(T), path].clone()
    inc[0] += params.log_start[path[0]]
    if T >= 2:
        inc[1] += params.log_trans1[path[0], path[1]]
        if T >= 3:
            key = (path[:-2] * N + path[1:-1]) * N + path[2:]
            tk = ((s.triples[:, 0] * N + s.triples[:, 1]) * N + s.triples[:, 2]).to(path.device)
            pos = torch.searchsorted(tk, key).clamp(max=tk.numel() - 1)
            val = params.log_trans2[pos]
            inc[2:] += torch.where(tk[pos] == key, val, torch.full_like(val, NEG_INF))
        inc[-1] += params.log_end2[path[-2], path[-1]]
    else:
        inc[0] += params.log_end1[path[0]]
    return inc


def states_to_segments(network: Network, path: Tensor, increments: Tensor | None = None) -> list[RecognizedSegment]:
    """Cut a composite state path (T,) into recognised segments at every node entry."""
    path = path[path >= 0].cpu()
    T = int(path.shape[0])
    if T == 0:
        return []
    s = network.model.structure
    starts = torch.zeros(T, dtype=torch.bool)
    starts[0] = True
    if T > 1:
        pidx = s.pair_index[path[:-1], path[1:]]
        starts[1:] = network.entry_pair.cpu()[pidx.clamp(min=0)] | (pidx < 0)
    b = torch.flatnonzero(starts).tolist() if hasattr(torch, "flatnonzero") else starts.nonzero().flatten().tolist()
    ends = b[1:] + [T]
    inc = increments.cpu().double() if increments is not None else torch.zeros(T, dtype=torch.float64)
    csum = torch.cat([torch.zeros(1, dtype=torch.float64), torch.cumsum(inc, 0)])
    out = []
    for a, e in zip(b, ends):
        q = int(path[a])
        out.append(
            RecognizedSegment(
                network.labels[int(network.model_of_state[q])],
                a,
                e,
                float(csum[e] - csum[a]),
                int(network.node_of_state[q]),
            )
        )
    return out


def _decode_inputs(
    network: Network, x: Tensor, lengths: Tensor | Sequence[int] | None, penalties: bool, missing: str
) -> tuple[Tensor, Tensor, HMM2Params, Tensor]:
    """The checked runs x (B, T, D) on the model's dtype / device, lengths (B,), the detached
    decoding parameters and the log-densities (B, T, N) of :func:`recognize`."""
    if missing not in ("error", "marginalise"):
        raise ValueError(f"missing: expected one of ['error', 'marginalise'], got {missing!r}")
    model = network.model
    if not isinstance(x, Tensor):
        raise ValueError(f"x: expected a tensor (B, T, D), got {type(x).__name__}")
    if x.dim() == 2:
        x = x[None]
    if x.dim() != 3 or x.shape[-1] != model.emission.n_features:
        raise ValueError(f"x: expected shape (B, T, {model.emission.n_features}), got {tuple(x.shape)}")
    B, T, _ = x.shape
    if lengths is None:
        lengths = torch.full((B,), T, dtype=torch.long)
    lengths = torch.as_tensor(lengths, dtype=torch.long)
    if lengths.shape != (B,) or bool((lengths < 1).any()) or bool((lengths > T).any()):
        raise ValueError(f"lengths: expected (B,) = ({B},) values in [1, {T}], got {lengths.tolist()}")
    x = x.to(dtype=model.dtype, device=model.device)
    params = network.decode_params if penalties else model.log_params()
    params = HMM2Params(*[p.detach() for p in params[:5]], params.structure)
    valid = torch.arange(T, device=x.device)[None, :] < lengths.to(x.device)[:, None]
    x = torch.where(valid[..., None], x, torch.zeros_like(x))
    inf = torch.isinf(x) | (torch.isnan(x) if missing == "error" else torch.zeros_like(x, dtype=torch.bool))
    if bool(inf.any()):
        b, t, d = (int(v) for v in inf.nonzero()[0])
        what = "NaN (a missing reading; decode with missing='marginalise')" if x[b, t, d] != x[b, t, d] else "inf"
        raise ValueError(f"x: sequence {b}, frame {t}, feature {d}: {what}")
    if missing == "marginalise" and bool(torch.isnan(x).any()):
        log_obs = model.emission.score_missing(x).log_prob
    else:
        log_obs = model.emission.log_prob(x)
    return x, lengths, params, log_obs


@torch.no_grad()
def recognize(
    network: Network,
    x: Tensor,
    lengths: Tensor | Sequence[int] | None = None,
    beam: float | None = None,
    backend: str = "auto",
    penalties: bool = True,
    missing: str = "error",
) -> Recognition:
    """Recognise whole runs: x (B, T, D) in the network's dtype/device (a (T, D) run is one
    batch of 1), lengths (B,). backend 'auto' uses the core's Viterbi (numba on CPU) when no beam
    is given, else :func:`beam_viterbi` (torch, any device); 'torch' forces the latter.
    penalties=False decodes with the plain probabilities (no insertion control).
    ``missing="marginalise"``: NaN readings in the valid frames are integrated out of the
    densities (``score_missing``); ``"error"``: a NaN reading is refused."""
    if backend not in ("auto", "torch", "numba"):
        raise ValueError(f"backend: unknown {backend!r} (use 'auto', 'torch' or 'numba')")
    x, lengths, params, log_obs = _decode_inputs(network, x, lengths, penalties, missing)
    B = x.shape[0]
    if backend == "torch" or beam is not None or x.device.type != "cpu":
        vit = beam_viterbi(params, log_obs, lengths, beam)
    else:
        vit = inference.viterbi(
            params, log_obs, lengths.to(x.device), backend="numba" if backend == "numba" else "auto"
        )
    segs = []
    for b in range(B):
        L = int(lengths[b])
        path = vit.states[b, :L]
        if bool((path < 0).any()):
            segs.append([])
            continue
        inc = path_increments(
            HMM2Params(*[p.cpu() for p in params[:5]], params.structure.to("cpu")), log_obs[b, :L].cpu(), path.cpu()
        )
        segs.append(states_to_segments(network, path, inc))
    return Recognition(segs, vit.states, vit.log_prob)


def recognize_run(network: Network, x: Tensor, beam: float | None = None) -> list[RecognizedSegment]:
    """One run x (T, D) -> its recognised segments."""
    return recognize(network, x, beam=beam).segments[0]


def label_posteriors(network: Network, state_posteriors: Tensor) -> Tensor:
    """State posteriors (B, T, N) of the composite model -> label posteriors (B, T, L), L =
    ``len(network.labels)``: per frame, the sum over the states of each member model."""
    B, T, N = state_posteriors.shape
    if N != network.n_states:
        raise ValueError(f"state_posteriors: expected (B, T, {network.n_states}), got {tuple(state_posteriors.shape)}")
    out = state_posteriors.new_zeros(B, T, len(network.labels))
    return out.index_add_(2, network.model_of_state.to(state_posteriors.device), state_posteriors)


@torch.no_grad()
def recognize_marginal(
    network: Network,
    x: Tensor,
    lengths: Tensor | Sequence[int] | None = None,
    backend: str = "auto",
    penalties: bool = True,
    missing: str = "error",
) -> Recognition:
    """Maximum-posterior-marginal labelling: per frame, the label whose states hold the largest
    posterior sum under the network's forward-backward (``inference.posteriors``, exact; with
    the decoding weights when ``penalties``), which maximises the expected number of correctly
    labelled frames (Viterbi maximises the probability of the whole path). Runs of equal
    labels are the segments (no grammar constraint between them: the labelling need not be a
    path of the network); a segment's ``node`` is that of its first frame's most probable
    state of the label, its ``score`` the sum of the frames' log label posteriors.
    x (B, T, D), lengths (B,) as :func:`recognize`; ``states`` (B, T) holds each frame's most
    probable state of the chosen label (-1 at padding and for runs of probability zero, whose
    segments are empty); ``log_prob`` (B,) the log-likelihood under the decoding weights."""
    if backend not in ("auto", "torch", "numba"):
        raise ValueError(f"backend: unknown {backend!r} (use 'auto', 'torch' or 'numba')")
    x, lengths, params, log_obs = _decode_inputs(network, x, lengths, penalties, missing)
    B, T, _ = x.shape
    post = inference.posteriors(params, log_obs, lengths.to(x.device), backend=backend)
    gamma = post.state_posteriors
    if bool(torch.isnan(gamma).any()):
        raise ValueError("x: the forward-backward gave NaN state posteriors (NaN log-densities?)")
    lab_post = label_posteriors(network, gamma)  # (B, T, L)
    labels = lab_post.argmax(2)  # (B, T)
    of_state = network.model_of_state.to(gamma.device)
    own = of_state[None, None, :] == labels[..., None]  # (B, T, N): states of the chosen label
    states = torch.where(own, gamma, torch.full_like(gamma, -1.0)).argmax(2)
    valid = torch.arange(T, device=x.device)[None, :] < lengths.to(x.device)[:, None]
    possible = torch.isfinite(post.log_lik)
    states = torch.where(valid & possible[:, None], states, torch.full_like(states, -1))
    chosen = lab_post.gather(2, labels[..., None])[..., 0].double().cpu()
    labels, states_cpu = labels.cpu(), states.cpu()
    node_of_state = network.node_of_state.cpu()
    segs: list[list[RecognizedSegment]] = []
    for b in range(B):
        L = int(lengths[b])
        if not bool(possible[b]):
            segs.append([])
            continue
        lab, q, logp = labels[b, :L], states_cpu[b, :L], chosen[b, :L].log()
        cuts = [0] + ((lab[1:] != lab[:-1]).nonzero().flatten() + 1).tolist() + [L]
        segs.append(
            [
                RecognizedSegment(
                    network.labels[int(lab[a])], a, e, float(logp[a:e].sum()), int(node_of_state[int(q[a])])
                )
                for a, e in zip(cuts[:-1], cuts[1:])
            ]
        )
    return Recognition(segs, states, post.log_lik)
