"""Streaming Viterbi for a compiled decoding network, in scriptable torch ops.

The decoding HMM2 is compiled into an *augmented pair network*: the P pairs of its
``PairStructure`` keep their numbers, then come N start pairs ``(S, i)`` and one pre-start pair
``(S, S)`` (a virtual state S before the first frame). With that, every frame is the same
max-plus step: frame 0 enters ``(S, i)`` from ``(S, S)`` with ``log_start[i]``, frame 1 enters
``(i, j)`` from ``(S, i)`` with ``log_trans1[i, j]``, later frames follow the triples; the end
weight of a pair is ``log_end1[i]`` on ``(S, i)`` (1-frame runs) and ``log_end2[i, j]`` on real
pairs. Each pair's predecessors are padded into a table ``pred (P', R)`` sorted by source pair,
so ``max`` (first maximum wins) breaks ties exactly like the core's kernels (smallest source
pair). Scores are float64 and the emission densities are computed like the core's fused CPU
kernel (float64, rounded to the model's dtype), so paths equal ``HMM2.viterbi`` exactly.

Missing readings: a decoder built with ``missing="marginalise"`` takes NaN readings (a missing
reading; the feature pipeline carries NaN to every feature computed from it) and drops a NaN
feature from the density of every diagonal or spherical Gaussian component: the marginal of
the observed features, exactly (a frame with nothing observed scores 0); a frame without NaN
scores exactly as under ``"error"``. Full-covariance and network emissions cannot be built so
(a ``ValueError`` says so).

Online decoding: :meth:`StreamingDecoder.window` steps a block of frames from a given chart and
returns every frame's chart and back-pointers; the partial traceback (commits, the fixed-lag
fallback) runs on the host, in numpy, for this module and for the ONNX step alike
(:mod:`hmm2torch.deploy.host`).
"""

from __future__ import annotations

from typing import List, Optional, Tuple

import torch
from torch import Tensor, nn

from ..constants import LOG_2PI
from .host import ModuleDetector, check_missing

NEG_INF = float("-inf")


# ----------------------------------------------------------------------------------------
# compilation (plain Python, eager)


def emission_tables(emission) -> dict:
    """Per-component constants of a GaussianMixture, computed as the core's numba kernel does."""
    cov = getattr(emission, "covariance_type", None)
    if cov not in ("full", "diag", "spherical"):
        raise ValueError(f"emission: only GaussianMixture emissions can be exported, got {type(emission).__name__}")
    N, M, D = emission.n_states, emission.n_components, emission.n_features
    C = N * M
    with torch.no_grad():
        const = -0.5 * D * LOG_2PI
        log_w = emission.log_weights.double().reshape(C)
        if cov == "full":
            L = emission.scale_tril().double().reshape(C, D, D)
            eye = torch.eye(D, dtype=torch.float64).expand_as(L)
            U = torch.linalg.solve_triangular(L, eye, upper=False)
            Umu = (U @ emission.means.double().reshape(C, D, 1)).squeeze(-1)
            logdet = torch.diagonal(emission.scale_tril_raw.double(), dim1=-2, dim2=-1).sum(-1).reshape(C)
            W = U.reshape(C * D, D).transpose(0, 1).contiguous()  # (D, C*D)
            return dict(
                full=True,
                W=W,
                center=Umu.contiguous(),
                inv_var=torch.zeros(0, dtype=torch.float64),
                offset=(log_w - logdet + const),
                n_states=N,
                n_components=M,
                n_features=D,
                round32=emission.dtype == torch.float32,
            )
        lv = emission.log_var.double()
        if cov == "spherical":
            logdet = 0.5 * D * lv
            lv = lv[..., None].expand(N, M, D)
        else:
            logdet = 0.5 * lv.sum(-1)
        return dict(
            full=False,
            W=torch.zeros(0, 0, dtype=torch.float64),
            center=emission.means.double().reshape(C, D).contiguous(),
            inv_var=torch.exp(-lv).reshape(C, D).contiguous(),
            offset=(log_w - logdet.reshape(C) + const),
            n_states=N,
            n_components=M,
            n_features=D,
            round32=emission.dtype == torch.float32,
        )


def network_tables(model, state_labels: Tensor, params=None, segment_pairs: Tensor | None = None) -> dict:
    """The augmented pair network of an HMM2 (see the module docstring).

    params: decoding parameters (``HMM2Params`` on the model's structure, e.g. the recognition
    network's ``decode_params`` with insertion penalties; default ``model.log_params()``);
    segment_pairs (P,) bool: real pairs whose second frame starts a new segment even when the
    label does not change (the recognition network's node entries); default none."""
    with torch.no_grad():
        p = model.log_params() if params is None else params
    s = p.structure.to("cpu")
    N, P = s.n_states, s.n_pairs
    lt2 = p.log_trans2.detach().double().cpu()
    lt1 = p.log_trans1.detach().double().cpu()
    ls = p.log_start.detach().double().cpu()
    le1 = p.log_end1.detach().double().cpu()
    le2 = p.log_end2.detach().double().cpu()
    SS = P + N
    n_aug = P + N + 1
    pi, pj = s.pairs[:, 0], s.pairs[:, 1]
    # (dst, src, value): triples, first steps, starts
    bd = s.by_dst
    dst = [s.dst[bd], torch.empty(0, dtype=torch.long), torch.arange(P, P + N)]
    src = [s.src[bd], torch.empty(0, dtype=torch.long), torch.full((N,), SS, dtype=torch.long)]
    val = [lt2[bd], torch.empty(0, dtype=torch.float64), ls]
    t1 = lt1[pi, pj]
    ok = torch.isfinite(t1)
    dst[1], src[1], val[1] = torch.arange(P)[ok], (P + pi)[ok], t1[ok]
    dst, src, val = torch.cat(dst), torch.cat(src), torch.cat(val)
    order = torch.argsort(dst * (n_aug + 1) + src)
    dst, src, val = dst[order], src[order], val[order]
    counts = torch.bincount(dst, minlength=n_aug)
    R = max(1, int(counts.max()))
    first = torch.cumsum(counts, 0) - counts
    slot = torch.arange(dst.numel()) - first[dst]
    pred = torch.full((n_aug, R), SS, dtype=torch.long)
    log_a = torch.full((n_aug, R), NEG_INF, dtype=torch.float64)
    pred[dst, slot] = src
    log_a[dst, slot] = val
    pair_state = torch.cat([pj, torch.arange(N), torch.zeros(1, dtype=torch.long)])
    end = torch.cat([le2[pi, pj], le1, torch.full((1,), NEG_INF, dtype=torch.float64)])
    init = torch.full((n_aug,), NEG_INF, dtype=torch.float64)
    init[SS] = 0.0
    state_labels = torch.as_tensor(state_labels, dtype=torch.long).reshape(-1)
    if state_labels.numel() != N:
        raise ValueError(f"state_labels: expected {N} entries (one per network state), got {state_labels.numel()}")
    pair_label = state_labels[pair_state].clone()
    pair_label[SS] = -1
    pair_start = torch.zeros(n_aug, dtype=torch.bool)
    if segment_pairs is not None:
        sp = torch.as_tensor(segment_pairs, dtype=torch.bool).reshape(-1).cpu()
        if sp.numel() != P:
            raise ValueError(f"segment_pairs: expected {P} entries (one per pair), got {sp.numel()}")
        pair_start[:P] = sp
    return dict(
        pred=pred,
        log_a=log_a,
        pair_state=pair_state,
        end=end,
        init=init,
        pair_label=pair_label,
        pair_start=pair_start,
        n_pairs=n_aug,
        n_real_pairs=P,
        n_states=N,
        n_triples=s.n_triples,
    )


def context_frames(pipeline) -> int:
    """Raw frames of history the pipeline needs for one output frame (``window - 1`` per
    Derivative and per RollingMin, ``reach - 1`` for a RollingMin reaching back)."""
    steps = pipeline.config().get("steps", []) if hasattr(pipeline, "config") else []
    return max(
        1,
        sum(
            int(st.get("window", 2)) - 1
            if st.get("type") == "Derivative"
            else int(st.get("reach", st.get("window", 1))) - 1
            if st.get("type") == "RollingMin"
            else 0
            for st in steps
        ),
    )


# ----------------------------------------------------------------------------------------
# the scriptable decoder


class StreamingDecoder(nn.Module):
    """Feature pipeline + emission + compiled network: offline ``forward`` and online ``push``.

    ``forward(frames (T, D_in)) -> (labels (T,), states (T,), score (), segments (S, 3))``
    with segments ``[label, start, end)``; ``window(frames (F, D_in), context (C, D_in), chart
    (P',)) -> (charts (F, P'), backptr (F, P'))`` steps a block online (driven by
    :class:`hmm2torch.deploy.host.ModuleDetector`). ``max_lag``: the online host's default lag.
    ``missing``: ``"error"`` (a NaN reading is refused by frame and sensor) or ``"marginalise"``
    (see the module docstring).
    """

    def __init__(
        self,
        pipeline: nn.Module,
        emission: dict,
        network: dict,
        label_names: List[str],
        n_inputs: int,
        max_lag: int = 100,
        scorer: Optional[nn.Module] = None,
        scorer_index: Optional[Tensor] = None,
        missing: str = "error",
    ) -> None:
        super().__init__()
        check_missing(missing)
        if missing == "marginalise" and (scorer is not None or bool(emission["full"])):
            kind = "a network emission" if scorer is not None else "a full-covariance Gaussian emission"
            raise ValueError(
                f"missing: 'marginalise' is not available for {kind} in the streaming decoder (it marginalises "
                "diagonal and spherical Gaussians only); use missing='error'"
            )
        self.missing: str = missing
        self.marginalise: bool = missing == "marginalise"
        # a network emission (hmm2torch.neural.NeuralScorer): scores of its states, picked per
        # network state by scorer_index; frames are scored per call (context windows see the
        # frames of that call: online pushes equal offline decoding for context (0, 0))
        self.has_scorer: bool = scorer is not None
        self.scorer = scorer if scorer is not None else nn.Identity()
        self.register_buffer(
            "scorer_index",
            torch.zeros(0, dtype=torch.long)
            if scorer_index is None
            else torch.as_tensor(scorer_index, dtype=torch.long).clone(),
        )
        if not isinstance(max_lag, int) or isinstance(max_lag, bool) or max_lag < 1:
            raise ValueError(f"max_lag: expected a positive integer, got {max_lag!r}")
        self.pipeline = pipeline
        self.label_names: List[str] = [str(n) for n in label_names]
        self.n_inputs: int = int(n_inputs)
        self.context_rows: int = context_frames(pipeline)
        self.max_lag: int = int(max_lag)
        self.full: bool = bool(emission["full"])
        self.round32: bool = bool(emission["round32"])
        self.n_states: int = int(emission["n_states"])
        self.n_components: int = int(emission["n_components"])
        self.n_features: int = int(emission["n_features"])
        self.n_pairs: int = int(network["n_pairs"])
        self.register_buffer("em_W", emission["W"].double().contiguous().detach().clone())
        self.register_buffer("em_center", (emission["center"].double().contiguous()).detach().clone())
        self.register_buffer("em_inv_var", (emission["inv_var"].double().contiguous()).detach().clone())
        self.register_buffer("em_offset", (emission["offset"].double().contiguous()).detach().clone())
        # per component and feature: what a missing feature takes off the log-density's constant
        # terms, 0.5 * (log 2 pi + log var) (diagonal / spherical components only)
        inv_var = emission["inv_var"].double()
        self.register_buffer(
            "em_missing_half",
            (0.5 * (LOG_2PI - torch.log(inv_var))).contiguous().detach().clone()
            if self.marginalise
            else torch.zeros(0, 0, dtype=torch.float64),
        )
        self.register_buffer("pred", (network["pred"].long().contiguous()).detach().clone())
        self.register_buffer("pred_flat", (network["pred"].long().reshape(-1).contiguous()).detach().clone())
        self.register_buffer("log_a", (network["log_a"].double().contiguous()).detach().clone())
        self.register_buffer("pair_state", (network["pair_state"].long()).detach().clone())
        self.register_buffer("pair_label", (network["pair_label"].long()).detach().clone())
        ps = network.get("pair_start")
        if ps is None:
            ps = torch.zeros(self.n_pairs, dtype=torch.bool)
        self.register_buffer("pair_start", ps.to(torch.bool).detach().clone())
        self.register_buffer("end_w", (network["end"].double()).detach().clone())
        self.register_buffer("init_chart", (network["init"].double()).detach().clone())
        self.register_buffer("ident", (torch.arange(self.n_pairs, dtype=torch.long)).detach().clone())
        if max(network["pair_label"].max().item(), 0) >= len(self.label_names):
            raise ValueError("state_labels: a label index is out of range of label_names")

    # -------------------------------------------------------------- pieces
    def check_frames(self, frames: Tensor) -> Tensor:
        """(T, n_inputs) real frames as float32; a ValueError naming the first frame and sensor
        whose reading is not finite (NaN: a missing reading, allowed when built with
        ``missing="marginalise"``; inf; beyond float32)."""
        if frames.dim() != 2 or frames.size(1) != self.n_inputs:
            raise ValueError(
                "frames: expected shape (T, " + str(self.n_inputs) + ") of raw sensor "
                "frames, got " + str(list(frames.shape))
            )
        if frames.is_complex():
            raise ValueError("frames: complex values (expected real sensor readings)")
        x = frames.to(torch.float32)
        bad = ~torch.isfinite(x)
        if self.marginalise:
            bad = bad & ~torch.isnan(frames.to(torch.float64))
        if bool(bad.any()):
            where = bad.nonzero()[0]
            raise ValueError(
                "frames: frame "
                + str(int(where[0]))
                + ", sensor "
                + str(int(where[1]))
                + ": the reading "
                + str(float(frames[int(where[0]), int(where[1])].to(torch.float64)))
                + " is not a finite float32 number"
            )
        return x

    @torch.jit.export
    def features(self, frames: Tensor) -> Tensor:
        """(T, D_in) raw frames -> (T, D) features (float32)."""
        return self.pipeline(self.check_frames(frames))

    @torch.jit.export
    def log_obs(self, feats: Tensor) -> Tensor:
        """(T, D) features -> (T, N) float64 emission log-densities."""
        F = feats.size(0)
        C = self.n_states * self.n_components
        x = feats.to(torch.float64)
        if self.has_scorer:
            return self.scorer(x.unsqueeze(0))[0].index_select(1, self.scorer_index).to(torch.float64)
        if self.full:
            z = (x @ self.em_W).reshape(F, C, self.n_features) - self.em_center
            quad = (z * z).sum(-1)
            comp = self.em_offset - 0.5 * quad
        elif self.marginalise:
            miss = torch.isnan(x)  # (F, D): a missing feature leaves the density
            d = torch.where(miss.unsqueeze(1), torch.zeros_like(x).unsqueeze(1), x.unsqueeze(1) - self.em_center)
            quad = (d * d * self.em_inv_var).sum(-1)
            # no data-dependent branch: the ONNX trace keeps the correction (0 on complete frames)
            comp = self.em_offset - 0.5 * quad + miss.to(torch.float64) @ self.em_missing_half.t()
        else:
            d = x.unsqueeze(1) - self.em_center
            quad = (d * d * self.em_inv_var).sum(-1)
            comp = self.em_offset - 0.5 * quad
        if self.round32:
            comp = comp.to(torch.float32)
        comp = comp.reshape(F, self.n_states, self.n_components)
        if self.n_components == 1:
            out = comp[:, :, 0]
        else:
            out = torch.logsumexp(comp, -1)
        return out.to(torch.float64)

    def step(self, chart: Tensor, obs: Tensor) -> Tuple[Tensor, Tensor]:
        """One max-plus frame: chart (P',) -> (new chart (P',), back-pointers (P',))."""
        cand = chart.index_select(0, self.pred_flat).reshape(self.n_pairs, -1) + self.log_a
        best, arg = cand.max(1)
        new = best + obs.index_select(0, self.pair_state)
        bp = self.pred.gather(1, arg.unsqueeze(1)).squeeze(1)
        return new, bp

    # -------------------------------------------------------------- offline
    def forward(self, frames: Tensor) -> Tuple[Tensor, Tensor, Tensor, Tensor]:
        frames = self.check_frames(frames)
        T = frames.size(0)
        if T == 0:
            raise ValueError("frames: empty (0 frames)")
        obs = self.log_obs(self.pipeline(frames))
        chart = self.init_chart
        bps: List[Tensor] = []
        for t in range(T):
            chart, bp = self.step(chart, obs[t])
            bps.append(bp)
        final = chart + self.end_w
        score = final.max()
        cur = int(final.argmax())
        pairs = torch.empty(T, dtype=torch.long)
        for t in range(T - 1, -1, -1):
            pairs[t] = cur
            cur = int(bps[t][cur])
        states = self.pair_state.index_select(0, pairs)
        labels = self.pair_label.index_select(0, pairs)
        if not bool(torch.isfinite(score)):
            states = torch.full_like(states, -1)
            labels = torch.full_like(labels, -1)
        return labels, states, score, segments_of(labels, self.pair_start.index_select(0, pairs))

    # -------------------------------------------------------------- online
    @torch.jit.export
    def window(self, frames: Tensor, context: Tensor, chart: Tensor) -> Tuple[Tensor, Tensor]:
        """Step F >= 1 raw frames (F, D_in) online: ``context`` (C, D_in) the raw frames before
        them, ``chart`` (P',) float64 after the previous frame -> (charts (F, P') float64 after
        every frame, backptr (F, P') int64)."""
        frames = self.check_frames(frames)
        F = frames.size(0)
        if F == 0:
            raise ValueError("frames: empty (0 frames)")
        C = self.context_rows
        x = torch.cat([context.to(torch.float32), frames], 0)
        obs = self.log_obs(self.pipeline(x)[C:])
        if F == 1:
            chart, bp = self.step(chart, obs[0])
            return chart.unsqueeze(0), bp.unsqueeze(0)
        charts: List[Tensor] = []
        bps: List[Tensor] = []
        for f in range(F):
            chart, bp = self.step(chart, obs[f])
            charts.append(chart)
            bps.append(bp)
        return torch.stack(charts), torch.stack(bps)


def segments_of(labels: Tensor, starts: Optional[Tensor] = None) -> Tensor:
    """(T,) labels -> (S, 3) runs ``[label, start, end)``; ``starts`` (T,) bool also cuts a
    segment where it is True (a new feature of the same label)."""
    T = labels.size(0)
    if T == 0:
        return torch.zeros(0, 3, dtype=torch.long)
    cut = labels[1:] != labels[:-1]
    if starts is not None:
        cut = cut | starts[1:]
    change = cut.nonzero().reshape(-1) + 1
    starts = torch.cat([torch.zeros(1, dtype=torch.long), change])
    ends = torch.cat([change, torch.full((1,), T, dtype=torch.long)])
    return torch.stack([labels.index_select(0, starts), starts, ends], 1)


# ----------------------------------------------------------------------------------------
# the Python-facing detector: the host's, on this module (``push(frame(s)) -> [Feature]``,
# ``flush()`` at the end of a run; ``Detector(decoder, max_lag=None)``, the lag defaults to the
# decoder's)

Detector = ModuleDetector
