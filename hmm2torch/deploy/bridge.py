"""The recogniser contract of the deployment code, its checkpoint, and bridges to it.

A recogniser is a fitted ``FeaturePipeline`` + one decoding ``HMM2`` (usually a sparse
composite of feature models) + ``state_labels`` (the feature label of every network state) +
``label_names``. Networks are compiled by ``hmm2torch.recognition.compile_network`` (a grammar
over left-right feature models); :func:`from_network` wraps a compiled ``Network`` (decoding
parameters with the insertion penalty, a segment cut at every node entry), and
:func:`recognition_tracks` / :func:`load_tracks` / :func:`load_any_checkpoint` read the checkpoint
``scripts/recognize.py`` writes (one recogniser per track); :func:`as_recogniser` accepts all.
"""

from __future__ import annotations

import copy
import dataclasses
import os
from dataclasses import dataclass, field
from typing import Any

import torch
from torch import Tensor

from ..checkpoint import CheckpointError, load_checkpoint, model_from_spec, model_spec, save_checkpoint
from ..emissions import GaussianMixture
from ..features import FeaturePipeline
from ..inference import HMM2Params
from ..io_utils import finite_real, short_repr
from ..model import HMM2
from ..recognition.checkpoint import is_recognition_checkpoint, rebuild_recognition_state
from ..recognition.network import compile_network
from .host import check_frames, check_missing
from .streaming import StreamingDecoder, emission_tables, network_tables, segments_of

CHECKPOINT_FORMAT = "hmm2torch-recogniser"
CHECKPOINT_VERSION = 1
_PARAM_KEYS = ("log_start", "log_trans1", "log_trans2", "log_end1", "log_end2")


def check_log_weights(t: Any, name: str, shape: tuple[int, ...]) -> None:
    """A float tensor of ``shape`` holding log-weights (finite or ``-inf``; NaN and ``+inf``
    refused); a ``ValueError`` naming ``name`` otherwise."""
    if not isinstance(t, Tensor) or not t.is_floating_point():
        got = f"a {t.dtype} tensor" if isinstance(t, Tensor) else type(t).__name__
        raise ValueError(f"{name}: expected a float tensor, got {got}")
    if tuple(t.shape) != shape:
        raise ValueError(f"{name}: has shape {tuple(t.shape)}, expected {shape}")
    bad = torch.isnan(t) | (t == float("inf"))
    if bool(bad.any()):
        raise ValueError(f"{name}: holds NaN or +inf (first at flat index {int(bad.reshape(-1).nonzero()[0])})")


def network_spec(model: HMM2) -> dict[str, Any]:
    """Plain description of the decoding network (:func:`hmm2torch.checkpoint.model_spec`;
    GaussianMixture emissions only: the exported decoder computes their densities)."""
    if not isinstance(model.emission, GaussianMixture):
        raise ValueError(f"network: only GaussianMixture emissions are supported, got {type(model.emission).__name__}")
    return model_spec(model)


# ----------------------------------------------------------------------------------------
# the recogniser


@dataclass
class Recogniser:
    """pipeline: fitted FeaturePipeline (bound to the input sensors); network: the decoding
    HMM2; state_labels (N,): label index of every network state; label_names: the labels;
    sensors: input sensor specs (``SensorSpec`` or dicts with name/unit); frame_period in s;
    frame_spacing in m (nominal distance per frame, for latency in metres). missing: ``"error"``
    (a NaN reading in the frames is refused naming its frame and sensor) or ``"marginalise"``
    (NaN readings are passed to the network's marginalising path, and to the streaming decoder
    it builds); inf is refused under both."""

    pipeline: FeaturePipeline
    network: HMM2
    state_labels: Tensor
    label_names: list[str]
    sensors: list[Any] = field(default_factory=list)
    frame_period: float | None = None
    frame_spacing: float | None = None
    track: str | None = None
    meta: dict[str, Any] = field(default_factory=dict)
    decode_params: Any = None
    segment_pairs: Tensor | None = None
    missing: str = "error"

    def __post_init__(self) -> None:
        check_missing(self.missing)
        if not isinstance(self.network, HMM2):
            raise ValueError(f"network: expected an HMM2, got {type(self.network).__name__}")
        if not isinstance(self.pipeline, FeaturePipeline):
            raise ValueError(f"pipeline: expected a FeaturePipeline, got {type(self.pipeline).__name__}")
        if not isinstance(self.label_names, (list, tuple)) or not all(isinstance(n, str) for n in self.label_names):
            raise ValueError(f"label_names: expected a list of strings, got {type(self.label_names).__name__}")
        if not self.label_names:
            raise ValueError("label_names: empty")
        if not isinstance(self.sensors, (list, tuple)) or not all(
            isinstance(x, dict) and isinstance(x.get("name"), str) or dataclasses.is_dataclass(x) for x in self.sensors
        ):
            raise ValueError("sensors: expected a list of sensor specs (dicts with a string 'name')")
        for key in ("frame_period", "frame_spacing"):
            v = getattr(self, key)
            if v is not None and not (finite_real(v) and v > 0):
                raise ValueError(f"{key}: expected a finite number > 0 or None, got {short_repr(v)}")
        if self.track is not None and not isinstance(self.track, str):
            raise ValueError(f"track: expected a string or None, got {type(self.track).__name__}")
        if not isinstance(self.meta, dict):
            raise ValueError(f"meta: expected a dict, got {type(self.meta).__name__}")
        sl = self.state_labels
        if isinstance(sl, Tensor) and (sl.is_floating_point() or sl.is_complex() or sl.dtype == torch.bool):
            raise ValueError(f"state_labels: expected integer label indices, got dtype {sl.dtype}")
        if isinstance(sl, (list, tuple)) and not all(
            isinstance(x, str) or isinstance(x, int) and not isinstance(x, bool) for x in sl
        ):
            raise ValueError("state_labels: expected label names or integer label indices")
        if isinstance(sl, (list, tuple)) and sl and isinstance(sl[0], str):
            unknown = sorted(set(sl) - set(self.label_names))
            if unknown:
                raise ValueError(f"state_labels: labels {unknown} are not in label_names")
            sl = [self.label_names.index(s) for s in sl]
        self.state_labels = torch.as_tensor(sl, dtype=torch.long).reshape(-1)
        if self.state_labels.numel() != self.network.n_states:
            raise ValueError(f"state_labels: expected {self.network.n_states} entries, got {self.state_labels.numel()}")
        if bool(((self.state_labels < 0) | (self.state_labels >= len(self.label_names))).any()):
            raise ValueError(f"state_labels: indices must lie in [0, {len(self.label_names)})")
        self.label_names = [str(n) for n in self.label_names]
        self.sensors = [s if isinstance(s, dict) else dataclasses.asdict(s) for s in self.sensors]
        if not self.sensors:
            self.sensors = [{"name": n, "unit": ""} for n in self.pipeline.input_names]
        if self.pipeline.input_names and [s["name"] for s in self.sensors] != list(self.pipeline.input_names):
            raise ValueError(f"sensors: names differ from the pipeline's bound inputs {self.pipeline.input_names}")
        out = len(self.pipeline.output_names) if self.pipeline.output_names else None
        if out is not None and out != self.network.emission.n_features:
            raise ValueError(
                f"network: emission has {self.network.emission.n_features} features, the pipeline outputs {out}"
            )
        self._check_features()
        s = self.network.structure
        if self.decode_params is not None:
            dp = self.decode_params
            if not isinstance(dp, HMM2Params) or not torch.equal(dp.structure.triples.cpu(), s.triples.cpu()):
                raise ValueError("decode_params: expected HMM2Params on the network's structure")
            N = self.network.n_states
            for key, shape in zip(_PARAM_KEYS, ((N,), (N, N), (s.n_triples,), (N,), (N, N))):
                check_log_weights(getattr(dp, key), f"decode_params: {key}", shape)
            self.decode_params = HMM2Params(*[t.detach().cpu() for t in dp[:5]], s)
        if self.segment_pairs is not None:
            sp = self.segment_pairs
            if not isinstance(sp, Tensor) or sp.dtype != torch.bool:
                got = f"a {sp.dtype} tensor" if isinstance(sp, Tensor) else type(sp).__name__
                raise ValueError(f"segment_pairs: expected a bool tensor, got {got}")
            self.segment_pairs = sp.reshape(-1).cpu()
            if self.segment_pairs.numel() != s.n_pairs:
                raise ValueError(
                    f"segment_pairs: expected {s.n_pairs} entries (one per pair), got {self.segment_pairs.numel()}"
                )

    @property
    def n_inputs(self) -> int:
        return len(self.sensors)

    @torch.no_grad()
    def _check_features(self) -> None:
        """The pipeline computes ``emission.n_features`` features from ``n_inputs`` sensors
        (a probe of a few zero frames: a fitted step of another width fails here, not on the
        first real frames)."""
        D = self.network.emission.n_features
        try:
            y = self.pipeline(torch.zeros(4, self.n_inputs))
        except (RuntimeError, ValueError, IndexError) as e:
            raise ValueError(
                f"pipeline: cannot compute features of {self.n_inputs} sensors ({type(e).__name__}: {e})"
            ) from None
        if y.dim() != 2 or y.shape[1] != D:
            raise ValueError(f"pipeline: outputs {tuple(y.shape[1:])} features per frame, the network's emission {D}")

    # -------------------------------------------------------------- eager reference
    @torch.no_grad()
    def features(self, frames) -> Tensor:
        """(T, F) features of raw frames (T, n_inputs): finite real numbers (NaN too under
        ``missing="marginalise"``), else a ``ValueError`` naming the first bad frame and sensor."""
        x = check_frames(
            frames, self.n_inputs, [s["name"] for s in self.sensors], allow_single=False, missing=self.missing
        )
        return self.pipeline(torch.from_numpy(x))

    @torch.no_grad()
    def decode(self, frames) -> tuple[Tensor, Tensor, Tensor]:
        """Eager offline decode (the core's Viterbi, with ``decode_params`` when set):
        labels (T,), states (T,), log_prob ()."""
        x = self.features(frames)[None].to(self.network.dtype)
        if x.shape[1] == 0:
            raise ValueError("frames: no frames to decode (expected shape (T, n_inputs) with T >= 1)")
        # the models' marginalising path only when asked: "error" calls exactly what it always did
        kw = {"missing": "marginalise"} if self.missing == "marginalise" else {}
        if self.decode_params is None:
            vit = self.network.viterbi(x, **kw)
        else:
            from .. import inference

            emission = self.network.emission
            log_obs = emission.score_missing(x).log_prob if kw else emission.log_prob(x)
            vit = inference.viterbi(self.decode_params, log_obs, torch.tensor([x.shape[1]]))
        states = vit.states[0]
        labels = torch.where(states >= 0, self.state_labels[states.clamp(min=0)], torch.full_like(states, -1))
        return labels, states, vit.log_prob[0]

    def segment_starts(self, states: Tensor) -> Tensor | None:
        """(T,) bool: frames that start a new segment of the same label (node entries)."""
        if self.segment_pairs is None or states.numel() < 2 or bool((states < 0).any()):
            return None
        pidx = self.network.structure.pair_index.cpu()[states[:-1], states[1:]]
        return torch.cat([torch.zeros(1, dtype=torch.bool), self.segment_pairs[pidx.clamp(min=0)] | (pidx < 0)])

    def segments(self, frames) -> list[tuple[str, int, int]]:
        labels, states, _ = self.decode(frames)
        return [
            (self.label_names[int(l)] if l >= 0 else "<none>", int(s), int(e))
            for l, s, e in segments_of(labels, self.segment_starts(states)).tolist()
        ]

    def decoder(self, max_lag: int = 100):
        """An eager :class:`StreamingDecoder` of this recogniser."""
        em = self.network.emission
        scorer = getattr(getattr(em, "shared", None), "scorer", None)
        if scorer is not None:  # a network emission (hmm2torch.neural), indexed per network state
            N, D = em.n_states, em.n_features
            tables = dict(
                full=False,
                W=torch.zeros(0, 0, dtype=torch.float64),
                center=torch.zeros(N, D, dtype=torch.float64),
                inv_var=torch.zeros(N, D, dtype=torch.float64),
                offset=torch.zeros(N, dtype=torch.float64),
                n_states=N,
                n_components=1,
                n_features=D,
                round32=False,
            )
            return StreamingDecoder(
                copy.deepcopy(self.pipeline),
                tables,
                network_tables(self.network, self.state_labels, self.decode_params, self.segment_pairs),
                self.label_names,
                self.n_inputs,
                max_lag=max_lag,
                scorer=scorer(),
                scorer_index=em.index,
                missing=self.missing,
            )
        return StreamingDecoder(
            copy.deepcopy(self.pipeline),
            emission_tables(em),
            network_tables(self.network, self.state_labels, self.decode_params, self.segment_pairs),
            self.label_names,
            self.n_inputs,
            max_lag=max_lag,
            missing=self.missing,
        )

    # -------------------------------------------------------------- checkpoint
    def state(self) -> dict[str, Any]:
        return {
            "format": CHECKPOINT_FORMAT,
            "format_version": CHECKPOINT_VERSION,
            "pipeline": {"config": self.pipeline.config(), "state_dict": self.pipeline.state_dict()},
            "network": network_spec(self.network),
            "state_labels": self.state_labels.tolist(),
            "label_names": list(self.label_names),
            "sensors": self.sensors,
            "frame_period": self.frame_period,
            "frame_spacing": self.frame_spacing,
            "track": self.track,
            "meta": dict(self.meta),
            "decode_params": None
            if self.decode_params is None
            else {k: getattr(self.decode_params, k).clone() for k in _PARAM_KEYS},
            "segment_pairs": None if self.segment_pairs is None else self.segment_pairs.clone(),
            "missing": self.missing,
        }

    def save(self, path: str) -> str:
        """Write the checkpoint (tensors + plain data, loads with ``torch.load(weights_only=True)``)
        atomically (temp file + os.replace)."""
        return save_checkpoint(self.state(), str(path))

    @classmethod
    def from_state(cls, st: dict[str, Any], source: str = "<state>") -> "Recogniser":
        if not isinstance(st, dict) or st.get("format") != CHECKPOINT_FORMAT:
            raise ValueError(f"{source}: not a {CHECKPOINT_FORMAT} checkpoint")
        if st.get("format_version") != CHECKPOINT_VERSION:
            raise ValueError(
                f"{source}: checkpoint format version {st.get('format_version')!r}, "
                f"this code reads version {CHECKPOINT_VERSION}"
            )
        try:
            pipe = FeaturePipeline.from_state_dict(st["pipeline"]["state_dict"])
        except (KeyError, RuntimeError, TypeError, ValueError, AttributeError, IndexError) as e:
            raise CheckpointError(
                f"{source}: malformed recogniser checkpoint: pipeline ({type(e).__name__}: {e})"
            ) from e
        net = model_from_spec(st.get("network"), f"{source}: network")
        try:
            dp = st.get("decode_params")
            if dp is not None:
                if not isinstance(dp, dict):
                    raise ValueError(f"decode_params: expected a dict of tensors or null, got {type(dp).__name__}")
                dp = HMM2Params(*[dp[k] for k in _PARAM_KEYS], net.structure)
            return cls(
                pipe,
                net,
                st["state_labels"],
                st["label_names"],
                st["sensors"],
                st.get("frame_period"),
                st.get("frame_spacing"),
                st.get("track"),
                st.get("meta", {}),
                dp,
                st.get("segment_pairs"),
                st.get("missing", "error"),
            )
        except KeyError as e:
            raise CheckpointError(f"{source}: malformed recogniser checkpoint (no {e.args[0]!r})") from None
        except (RuntimeError, TypeError, ValueError, AttributeError, IndexError) as e:
            raise CheckpointError(
                f"{source}: {e}"
                if isinstance(e, ValueError)
                else f"{source}: malformed recogniser checkpoint ({type(e).__name__}: {e})"
            ) from None

    @classmethod
    def load(cls, path: str) -> "Recogniser":
        """Read a checkpoint of :meth:`save` (``weights_only=True``); every failure is a
        ``ValueError`` naming the file."""
        path = str(path)
        return cls.from_state(load_checkpoint(path, "recogniser checkpoint"), path)


def as_recogniser(obj: Any) -> Recogniser:
    """A :class:`Recogniser` from itself, a checkpoint path, or any object that has a pipeline
    (``pipeline``/``features``), a decoding HMM2 (``network``/``hmm``/``model``),
    ``state_labels`` and ``label_names``/``labels`` (the recognition package's recogniser)."""
    if isinstance(obj, Recogniser):
        return obj
    if isinstance(obj, (str, os.PathLike)):
        return load_any_checkpoint(str(obj))
    if is_recognition_checkpoint(obj):
        tracks = list(obj["models"])
        if len(tracks) != 1:
            raise ValueError(
                f"recogniser: the recognition checkpoint has tracks {tracks}; use recognition_tracks(ckpt, track=...)"
            )
        return recognition_tracks(obj)[tracks[0]]

    def pick(*names):
        for n in names:
            v = getattr(obj, n, None)
            if v is not None and not callable(v) or isinstance(v, torch.nn.Module):
                return v
        return None

    pipe = pick("pipeline", "feature_pipeline", "features")
    net = pick("network", "hmm", "model", "decoding_model")
    sl = pick("state_labels", "state_label")
    names = pick("label_names", "labels")
    if pipe is None or net is None or sl is None or names is None:
        raise ValueError(
            f"recogniser: {type(obj).__name__} has no pipeline / network / state_labels / label_names attributes"
        )
    sensors = pick("sensors") or []
    return Recogniser(
        pipe,
        net,
        sl,
        list(names),
        list(sensors),
        pick("frame_period"),
        pick("frame_spacing"),
        pick("track"),
        dict(pick("meta") or {}),
    )


# ----------------------------------------------------------------------------------------
# the recognition package's networks and checkpoints (hmm2torch.recognition)

RECOGNITION_KEYS = ("models", "pipelines", "grammars")  # hmm2torch.recognition.checkpoint


def flatten_emission(emission) -> GaussianMixture:
    """One ``GaussianMixture`` equal to a recognition ``ConcatEmission`` (member mixtures
    concatenated along the state axis): the raw parameters are copied, so every density is
    bit-identical. A GaussianMixture is returned as it is."""
    if isinstance(emission, GaussianMixture):
        return emission
    members = list(getattr(emission, "members", []))
    index = getattr(emission, "index", None)
    if not members or index is None or not all(isinstance(m, GaussianMixture) for m in members):
        raise ValueError(
            f"network: emission {type(emission).__name__} is neither a GaussianMixture nor a "
            "concatenation of GaussianMixtures"
        )
    m0 = members[0]
    for k, m in enumerate(members):
        if (m.n_components, m.n_features, m.covariance_type, m.dtype) != (
            m0.n_components,
            m0.n_features,
            m0.covariance_type,
            m0.dtype,
        ):
            raise ValueError(
                f"network: member emission {k} differs in components / features / covariance type / dtype from member 0"
            )
    idx = index.long().cpu()
    out = GaussianMixture(int(idx.numel()), m0.n_components, m0.n_features, m0.covariance_type, dtype=m0.dtype)
    with torch.no_grad():
        for name, par in out.named_parameters():
            par.copy_(torch.cat([getattr(m, name).detach().cpu() for m in members])[idx])
    return out


def from_network(
    network,
    pipeline: FeaturePipeline,
    track: str | None = None,
    sensors=None,
    frame_period: float | None = None,
    frame_spacing: float | None = None,
    meta: dict | None = None,
    missing: str = "error",
) -> Recogniser:
    """A :class:`Recogniser` from a compiled recognition ``Network``
    (``hmm2torch.recognition.compile_network``): its composite HMM2 with the emission flattened,
    its decoding parameters (insertion penalty, grammar scale), per-state labels = member model
    names, and a segment boundary at every node entry (as ``recognition.decode`` cuts segments);
    ``missing``: the recogniser's missing-reading policy."""
    model = network.model
    em = flatten_emission(model.emission)
    net = copy.deepcopy(model)
    net.emission = em
    return Recogniser(
        pipeline,
        net,
        network.model_of_state.cpu(),
        list(network.labels),
        list(sensors or []),
        frame_period,
        frame_spacing,
        track,
        dict(meta or {}),
        HMM2Params(*network.decode_params[:5], model.structure),
        network.entry_pair.cpu(),
        missing,
    )


def _corpus_info(corpus) -> dict[str, Any]:
    if corpus is None:
        return {}
    if isinstance(corpus, (str, os.PathLike)):
        from ..corpora import read_corpus

        corpus = read_corpus(str(corpus))
    return {"sensors": [dataclasses.asdict(s) for s in corpus.sensors], "frame_period": corpus.frame_period}


def recognition_tracks(
    ck: dict, source: str = "<checkpoint>", track: str | None = None, corpus=None
) -> dict[str, Recogniser]:
    """Recognisers of a ``scripts/recognize.py`` checkpoint (``hmm2torch.experiments.recognition``
    saves ``models`` {track: {label: HMM2}}, ``pipelines`` {track: FeaturePipeline state_dict},
    ``grammars`` {track: Grammar}, ``config``, ``summary``): every track's network is recompiled
    with ``compile_network`` and the config's ``entry_penalty`` / ``grammar_scale``, exactly as the
    experiment decoded it. ``track``: only that one. ``corpus`` (a Corpus or a corpus directory):
    sensor units and frame period (the checkpoint has only the sensor names)."""
    if not is_recognition_checkpoint(ck):
        raise ValueError(f"{source}: not a recognition checkpoint (needs keys {list(RECOGNITION_KEYS)})")
    if not all(isinstance(m, HMM2) for ms in ck["models"].values() for m in ms.values()):
        ck = rebuild_recognition_state(ck, source)  # the plain file content
    tracks = list(ck["models"])
    if track is not None and track not in tracks:
        raise ValueError(f"{source}: no track {track!r} (tracks: {tracks})")
    cfg = ck.get("config") or {}
    rcfg = cfg.get("recognition") or {} if isinstance(cfg, dict) else None
    if not isinstance(rcfg, dict):
        raise ValueError(f"{source}: config.recognition must be a dict")
    penalty = rcfg.get("entry_penalty", 0.0)
    penalty = 0.0 if penalty is None else penalty
    entries = penalty.items() if isinstance(penalty, dict) else [("", penalty)]
    for name, v in entries:
        if not finite_real(v):
            where = f"[{name!r}]" if name else ""
            raise ValueError(
                f"{source}: config.recognition.entry_penalty{where}: expected a finite number, got {short_repr(v)}"
            )
    scale = rcfg.get("grammar_scale", 1.0)
    scale = 1.0 if scale is None else scale
    if not (finite_real(scale) and scale > 0):
        raise ValueError(
            f"{source}: config.recognition.grammar_scale: expected a finite number > 0, got {short_repr(scale)}"
        )
    scale = float(scale)
    sensors = ck.get("sensors")
    if sensors is not None and (
        not isinstance(sensors, list)
        or not all(isinstance(x, dict) and isinstance(x.get("name"), str) for x in sensors)
    ):
        raise ValueError(f"{source}: 'sensors' must be a list of sensor specs (dicts with a string 'name')")
    info = {"sensors": sensors, "frame_period": ck.get("frame_period")}
    info.update({k: v for k, v in _corpus_info(corpus).items() if v is not None})
    spacing = ck.get("frame_spacing")
    out = {}
    for t in [track] if track is not None else tracks:
        try:
            pipe = FeaturePipeline.from_state_dict(ck["pipelines"][t])
            net = compile_network(ck["grammars"][t], ck["models"][t], entry_penalty=penalty, grammar_scale=scale)
        except (KeyError, RuntimeError, TypeError, ValueError, AttributeError, IndexError) as e:
            raise ValueError(
                f"{source}: malformed recognition checkpoint, track {t!r} ({type(e).__name__}: {e})"
            ) from None
        sensors = info.get("sensors") or []
        if sensors and [s["name"] if isinstance(s, dict) else s.name for s in sensors] != list(pipe.input_names):
            sensors = []  # another sensor set: keep the pipeline's names
        meta = {
            "source_format": "hmm2torch.recognition checkpoint",
            "experiment": cfg.get("name"),
            "tracks": tracks,
            "entry_penalty": penalty,
            "grammar_scale": scale,
            "grammar": getattr(ck["grammars"][t], "text", None),
            "background": list(rcfg.get("background") or []),
            "corpus": (cfg.get("corpus") or {}).get("name") if isinstance(cfg.get("corpus"), dict) else None,
        }
        try:
            out[t] = from_network(net, pipe, t, sensors, info.get("frame_period"), spacing, meta)
        except ValueError as e:
            raise ValueError(f"{source}: track {t!r}: {e}") from None
    return out


def _read(path: str) -> Any:
    """A checkpoint file's content, read safely (``weights_only=True``); recognition checkpoints
    with their models and grammars rebuilt."""
    st = load_checkpoint(str(path), "checkpoint")
    if is_recognition_checkpoint(st):
        return rebuild_recognition_state(st, str(path))
    return st


def load_tracks(path: str, corpus=None) -> dict[str, Recogniser]:
    """Every recogniser of a checkpoint file, by track: a recognition checkpoint gives one per
    track (indoor: left, right); this package's format gives its single track."""
    st = _read(path)
    if is_recognition_checkpoint(st):
        return recognition_tracks(st, str(path), corpus=corpus)
    rec = load_any_checkpoint(path)
    return {rec.track or "default": rec}


def load_any_checkpoint(path: str, track: str | None = None, corpus=None) -> Recogniser:
    """A recogniser from a checkpoint file: this package's format, a recognition checkpoint of
    ``scripts/recognize.py`` (``track`` picks the track; required when it has several), or any
    plain dict that :func:`as_recogniser` understands."""
    path = str(path)
    st = _read(path)
    if isinstance(st, dict) and st.get("format") == CHECKPOINT_FORMAT:
        return Recogniser.from_state(st, path)
    if is_recognition_checkpoint(st):
        tracks = list(st["models"])
        if track is None:
            if len(tracks) != 1:
                raise ValueError(f"{path}: the checkpoint has tracks {tracks}; pick one with track=")
            track = tracks[0]
        return recognition_tracks(st, path, track, corpus)[track]
    try:
        return as_recogniser(st)
    except ValueError as e:
        raise ValueError(f"{path}: not a recogniser checkpoint this code can read ({e})") from e
