"""The recognition job's typed config: dataclasses registered in Hydra's ConfigStore as the schema
of ``conf/recognize.yaml`` (``recognize_schema``). Each default lives here once; the YAML files
hold values. Hydra validates a composed config against them: an unknown key or a value of the
wrong type is refused at composition, naming the key.

``to_recognize_config(cfg)`` turns a composed ``DictConfig`` into these dataclasses (the stages
read typed fields, never the ``DictConfig``). Nodes that Hydra instantiates (``corpus``,
``features``, ``recognition.track_features``, ``callbacks``, ``logger``, ``hybrid.emission``)
are ``Any``: their own keys are those of the ``_target_`` they build.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Dict, List, Optional

from omegaconf import MISSING, DictConfig, OmegaConf

from ..recognition.discriminative_lightning import DiscriminativeConfig
from ..training.semi_supervised import SemiSupervisedConfig

__all__ = [
    "HMMConfig",
    "PlaceEMConfig",
    "ValidationConfig",
    "DocsConfig",
    "DecodeConfig",
    "OperatingPointConfig",
    "PairPlacesConfig",
    "OppositePlacesConfig",
    "RecognitionConfig",
    "StudyConfig",
    "HybridTrainConfig",
    "HybridSequenceConfig",
    "HybridConfig",
    "RecognizePaths",
    "RecognizeConfig",
    "register_recognize_schema",
    "to_recognize_config",
    "override",
    "nearest_key",
    "plain",
]


@dataclass
class HMMConfig:
    """One left-right HMM2 per place (``end="exit"`` so the exits are learned)."""

    n_states: int = 5
    n_components: int = 1
    covariance_type: str = "diag"
    topology: str = "left_right"
    skip: bool = False
    # None: Gaussian mixtures; or a partial emission factory node (conf/emission/robust.yaml:
    # ``+emission@hmm.emission=robust``) called with n_states, dim, n_components,
    # covariance_type and seed
    emission: Any = None


@dataclass
class PlaceEMConfig:
    """Baum-Welch of the place models on their segments, then embedded passes on whole runs."""

    n_iter: int = 8  # EM iterations on the segmented training corpus
    normalization: str = "second_order"  # or first_order (the HMM1 ablation)
    variance_floor: float = 0.01
    tol: float = 1.0e-4
    embedded_iter: int = 1  # HERest-style embedded re-estimation passes on whole runs (0: off)
    # error: a NaN reading stops training | marginalise: integrated out; in the recognize job it
    # follows the top-level ``missing`` (a disagreement is refused)
    missing: str = "error"

    def options(self) -> dict[str, Any]:
        """The ``EMModule`` options (everything but the iteration counts)."""
        from ..corpora.baselines import MISSING_BASELINES

        return {
            "normalization": self.normalization,
            "variance_floor": self.variance_floor,
            "tol": self.tol,
            # the experiment baselines (drop_frames, impute_mean) leave no missing reading to EM
            "missing": "error" if self.missing in MISSING_BASELINES else self.missing,
        }


@dataclass
class ValidationConfig:
    """The runs that choose the operating point (never the test runs)."""

    fraction: float = 0.2  # share of the training runs held out (0: none)
    n_runs: Optional[int] = None  # or a number of runs (overrides fraction)
    folds: Optional[int] = None  # k >= 2: k-fold cross-validation over the training runs instead
    seeds: Optional[List[int]] = None  # selection jobs with folds: pool the folds of these seeds
    only: bool = False  # stop after the validation grid (model-selection multiruns; no test decode)


@dataclass
class DocsConfig:
    """Where ``hmm2-report`` puts this run's tables (the job itself writes only its run folder)."""

    section: Optional[str] = None  # the generated section of ``path`` holding the printed tables
    select_section: Optional[str] = None  # validation-only jobs: the generated table of their rows
    path: str = "docs/recognition.md"  # relative to the directory hmm2-report runs in


@dataclass
class DecodeConfig:
    device: str = "auto"  # auto: cuda when a CUDA device is visible, else cpu; or cpu, cuda, cuda:N
    beam: Optional[float] = None  # log-score beam (None: exact Viterbi)
    batch_size: int = 16


@dataclass
class OperatingPointConfig:
    """The decode-time grid chosen on the validation runs (no retraining)."""

    entry_penalty: List[float] = field(default_factory=lambda: [0.0])
    grammar_scale: List[float] = field(default_factory=lambda: [1.0])
    criterion: str = "accuracy"  # recognised - inserted (% of seen), or recognized
    max_inserted: Optional[float] = None  # % of seen: only points inserting at most this compete


@dataclass
class PairPlacesConfig:
    """Two facing places of two tracks as one paired place; the scoring combines the tracks'
    events by the same rule (``places.channel_events``)."""

    tracks: List[str] = MISSING
    labels: List[str] = MISSING  # the single places of the two tracks, in the order of ``tracks``
    paired: str = MISSING
    min_overlap: float = 0.0
    relabel: bool = True  # false: the scoring rule only, no paired model


@dataclass
class OppositePlacesConfig:
    tracks: List[str] = MISSING
    background: str = MISSING
    labels: Dict[str, Dict[str, str]] = MISSING
    min_length: int = 5


@dataclass
class RecognitionConfig:
    tracks: List[str] = MISSING
    background: List[str] = field(default_factory=list)  # labels not scored as events
    grammar: Any = MISSING  # one grammar, or {track: grammar}
    scored_labels: List[str] = MISSING
    pair_places: Optional[PairPlacesConfig] = None
    opposite_places: Optional[OppositePlacesConfig] = None
    track_features: Dict[str, Any] = field(default_factory=dict)  # {track: feature pipeline node}
    estimate_edges: bool = True
    edge_smoothing: float = 0.5
    entry_penalty: Any = 0.0  # a log-weight per model entry, or {model: value, default: v}
    grammar_scale: float = 1.0
    penalty_sweep: List[float] = field(default_factory=list)  # extra test decodes (diagnostics)
    # None, or the keys of OperatingPointConfig (untyped here so that ``operating_point={...}`` can
    # replace a null on the command line; to_recognize_config types it)
    operating_point: Any = None
    tolerance: int = 0  # frames an event boundary may be off
    min_insertion_width: float = 0.0
    width_column: Optional[str] = None
    paper: Optional[str] = None
    # lattice-free MMI / boosted MMI fine-tuning of the EM-trained place models (off by default)
    discriminative: DiscriminativeConfig = field(default_factory=DiscriminativeConfig)
    # semi-supervised EM from a share of the training runs' labels (labelled_fraction 1: off)
    semi_supervised: SemiSupervisedConfig = field(default_factory=SemiSupervisedConfig)


@dataclass
class StudyConfig:
    """Seed studies: confusion counts between label groups, model duration pmfs."""

    groups: Dict[str, List[List[str]]] = field(default_factory=dict)  # name: [true labels, recognised labels]
    duration_labels: Dict[str, List[str]] = field(default_factory=dict)  # track: [labels]


@dataclass
class HybridTrainConfig:
    """Frame-level training of the network emission (``training.hybrid.train_frames``)."""

    max_epochs: int = 100
    patience: int = 10
    batch_size: int = 16
    chunk: int = 64
    lr: float = 3.0e-3
    weight_decay: float = 1.0e-4
    label_smoothing: float = 0.0  # of the frames' cross-entropy (training and validation loss)


@dataclass
class HybridSequenceConfig:
    """Sequence training after the frame rounds (``training.hybrid.sequence_train``)."""

    objective: str = "mmi"  # or ml
    n_epochs: int = 5
    lr: float = 1.0e-3
    batch_size: int = 8
    weight_decay: float = 0.0
    chunk_frames: int = 200
    boost: float = 0.0  # boosted MMI: denominator frames of another label raised by this
    frame_weight: float = 0.0  # weight of the frames' label log-posterior (cross-entropy) term
    # null: no validation; K: the validation split's objective after every epoch, stop after K
    # epochs without a better one, that epoch's network kept (the refit runs as many epochs)
    patience: Optional[int] = None


@dataclass
class HybridConfig:
    n_states: int = 1  # states per label
    initial: str = "gaussian"  # first targets: the Gaussian models' alignment, or uniform
    n_rounds: int = 2  # align / train rounds
    transition_iter: int = 3  # EM iterations of the transitions with the network fixed
    val_fraction: float = 0.2  # the end of the training part: early stopping, entry penalty, alpha
    refit: bool = True  # then retrain on the whole training part for the chosen epochs
    # the refit's network: "trained" (the fit part's network trained on) or "scratch" (a new one,
    # its normalisation and bins on the whole training part, trained for the chosen epochs)
    refit_from: str = "trained"
    refit_epochs_scale: float = 1.0  # the refit's frame epochs: this times the chosen epochs
    penalty_grid: List[float] = field(default_factory=lambda: [0.0])
    alpha_grid: List[float] = field(default_factory=lambda: [1.0])
    # emission scales (the scores' weight against the transitions and the grammar), chosen with the point
    scale_grid: List[float] = field(default_factory=lambda: [1.0])
    # weights of the per-frame forest's posteriors multiplied into the network's (a product of
    # experts; 0: the network alone), chosen with the point
    expert_weight_grid: List[float] = field(default_factory=lambda: [0.0])
    # frame labelling of the HMM2 systems, chosen with the point: viterbi and / or posterior
    # (per frame the label of largest posterior marginal)
    decoder_grid: List[str] = field(default_factory=lambda: ["viterbi"])
    # the point rule: segments (recognised - inserted, then frame accuracy) or frames (frame
    # accuracy, then recognised - inserted)
    point_criterion: str = "segments"
    forest_trees: int = 300
    forest_jobs: int = 1
    train: HybridTrainConfig = field(default_factory=HybridTrainConfig)
    # None, or the keys of HybridSequenceConfig (untyped here so that ``hybrid.sequence={...}`` can
    # replace a null on the command line; to_recognize_config types it)
    sequence: Any = None
    emission: Any = None  # a NeuralEmission node (conf/emission/mlp.yaml, conv.yaml)


@dataclass
class RecognizePaths:
    output_root: str = "${oc.env:HMM2_OUTPUT_ROOT,outputs}"  # every output of the command goes below it
    output_dir: str = "${output_dir}"  # what the callbacks / logger groups' paths refer to


@dataclass
class RecognizeConfig:
    """The root of ``conf/recognize.yaml``."""

    name: str = "recognize"
    corpus_path: Optional[str] = None  # a corpus directory (read_corpus) instead of building ``corpus``
    # a missing sensor reading (empty, ?, NaN): error (refused naming file / run, row and column, before
    # any training) or marginalise (kept as NaN, counted per run in the log and summary.json); the
    # experiment baselines drop_frames | impute_mean (hmm2torch.corpora.baselines) for comparisons only
    missing: str = "error"
    seed: int = 0
    seeds: Optional[List[int]] = None  # run once per simulator seed; mean +- std tables
    # with seeds: {key: [values]} variants on every seed (untyped so that ``compare={...}`` can
    # replace its null on the command line; run_seeds checks it)
    compare: Any = None
    validation: ValidationConfig = field(default_factory=ValidationConfig)
    docs: DocsConfig = field(default_factory=DocsConfig)
    min_segment_length: int = 1  # train each model on its segments of at least this many frames
    cache_dir: Optional[str] = None  # reuse the corpus and the trained models across decode-time settings
    hmm: HMMConfig = field(default_factory=HMMConfig)
    # em.missing follows the top-level missing (a disagreement is refused by to_recognize_config)
    em: PlaceEMConfig = field(default_factory=lambda: PlaceEMConfig(missing="${missing}"))
    decode: DecodeConfig = field(default_factory=DecodeConfig)
    output_dir: str = "${hydra:runtime.output_dir}"
    paths: RecognizePaths = field(default_factory=RecognizePaths)
    ckpt_path: Any = None  # resume the place models' EM: a run folder, a checkpoint file in one, or {track: file}
    corpus: Any = None
    features: Any = None
    recognition: RecognitionConfig = field(default_factory=RecognitionConfig)
    callbacks: Any = None
    logger: Any = None
    # where the job's Trainers run (conf/trainer/: trainer=ddp, trainer=slurm); null: one process
    trainer: Any = None
    cluster: Any = None  # conf/cluster/: Slurm nodes and tasks, read by trainer=slurm and hydra/launcher=slurm
    study: StudyConfig = field(default_factory=StudyConfig)
    hybrid: Optional[HybridConfig] = None  # set: the hybrid job (network emissions)


def register_recognize_schema() -> None:
    """Store :class:`RecognizeConfig` as ``recognize_schema`` (the first default of recognize.yaml)."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name="recognize_schema", node=RecognizeConfig)


def to_recognize_config(cfg: Any) -> RecognizeConfig:
    """A composed config (``DictConfig``, plain mapping or ``RecognizeConfig``) as the typed tree,
    interpolations resolved; validated against the schema (a ``ValueError`` naming the key)."""
    if isinstance(cfg, RecognizeConfig):
        from .preflight import resolve_device

        device = resolve_device(cfg.decode.device, "decode.device")
        if cfg.em.missing in ("${missing}", "error"):  # the default follows the top-level key
            cfg = dataclasses.replace(cfg, em=dataclasses.replace(cfg.em, missing=cfg.missing))
        cfg = _with_one_missing(cfg)
        return (
            cfg
            if device == cfg.decode.device
            else dataclasses.replace(cfg, decode=dataclasses.replace(cfg.decode, device=device))
        )
    from omegaconf.errors import ConfigKeyError, OmegaConfBaseException

    try:
        node = cfg if isinstance(cfg, DictConfig) else OmegaConf.create(cfg)
        node = OmegaConf.merge(OmegaConf.structured(RecognizeConfig), node)
        return _with_one_missing(_typed_tree(node))
    except OmegaConfBaseException as exc:
        key = getattr(exc, "full_key", None)
        hint = ""
        if key and isinstance(exc, ConfigKeyError):
            from .preflight import config_keys

            near = nearest_key(str(key), config_keys(OmegaConf.structured(RecognizeConfig)))
            hint = f" (did you mean {near}?)" if near else ""
        raise ValueError(f"{key or 'config'}: {exc}{hint}") from None


def _with_one_missing(cfg: RecognizeConfig) -> RecognizeConfig:
    """``cfg`` when ``em.missing`` (which follows ``missing``) agrees with the top-level
    ``missing``; a ``ValueError`` naming both otherwise (the job has one missing-reading policy)."""
    if cfg.em.missing != cfg.missing:
        raise ValueError(
            f"em.missing: {cfg.em.missing!r} disagrees with the job's missing: {cfg.missing!r}; set the "
            "top-level missing only (em.missing follows it)"
        )
    return cfg


def _typed_tree(node: DictConfig) -> RecognizeConfig:
    """A structured recognize node as the typed tree: the untyped fields as plain containers,
    then the two untyped nodes that have a schema of their own typed by it."""
    from .preflight import resolve_device

    typed = _untyped_as_plain(OmegaConf.to_object(node), OmegaConf.to_container(node, resolve=True))
    typed.decode.device = resolve_device(typed.decode.device, "decode.device")
    if typed.hybrid is not None and typed.hybrid.sequence is not None:
        typed.hybrid.sequence = _typed_node(HybridSequenceConfig, typed.hybrid.sequence, "hybrid.sequence")
    if typed.recognition.operating_point is not None:
        typed.recognition.operating_point = _typed_node(
            OperatingPointConfig, typed.recognition.operating_point, "recognition.operating_point"
        )
    return typed


def _typed_node(cls: type, node: Any, key: str) -> Any:
    """An untyped node of the schema (a mapping) as its dataclass ``cls``, checked by name."""
    if isinstance(node, cls):
        return node
    if not isinstance(node, dict):
        raise ValueError(f"{key}: expected null or a mapping, got {node!r}")
    names = sorted(f.name for f in dataclasses.fields(cls))
    unknown = sorted(set(node) - set(names))
    if unknown:
        near = nearest_key(unknown[0], names)
        raise ValueError(
            f"{key}.{unknown[0]}: not a key of {cls.__name__}" + (f"; did you mean {key}.{near}?" if near else "")
        )
    return OmegaConf.to_object(OmegaConf.merge(OmegaConf.structured(cls), node))


def _untyped_as_plain(obj: Any, data: Any, path: str = "") -> Any:
    """The ``Any`` fields of the typed tree (nodes Hydra instantiates, typed by their own schemas)
    as plain containers, so that every stage sees dicts there; a key of ``data`` that the
    dataclass does not have (forced in with ``+key=...``) is a ``ValueError`` naming it."""
    names = {f.name for f in dataclasses.fields(obj)}
    unknown = sorted(set(data) - names)
    if unknown:
        near = nearest_key(unknown[0], sorted(names))
        raise ValueError(
            f"{path}{unknown[0]}: not a key of {type(obj).__name__} ({f'did you mean {path}{near}? ' if near else ''}"
            f"its keys: {', '.join(sorted(names))})"
        )
    for f in dataclasses.fields(obj):
        value = getattr(obj, f.name)
        if "Any" in str(f.type):
            setattr(obj, f.name, data[f.name])
        elif dataclasses.is_dataclass(value) and not isinstance(value, type):
            _untyped_as_plain(value, data[f.name], f"{path}{f.name}.")
    return obj


def override(cfg: RecognizeConfig, updates: dict[str, Any]) -> RecognizeConfig:
    """A copy of ``cfg`` with dotted keys set (``{"em.normalization": "first_order"}``), checked
    against the schema like a command-line override (a ``ValueError`` naming the key)."""
    from omegaconf.errors import OmegaConfBaseException

    if "missing" in updates and "em.missing" not in updates:  # em.missing follows the top-level key
        updates = {**updates, "em.missing": updates["missing"]}
    node = OmegaConf.structured(cfg)
    try:
        for key, value in updates.items():
            OmegaConf.update(node, key, value, merge=False)
        return _typed_tree(node)
    except OmegaConfBaseException as exc:
        raise ValueError(f"{getattr(exc, 'full_key', None) or 'config'}: {exc}") from None


def nearest_key(key: str, keys: List[str]) -> Optional[str]:
    """The key of ``keys`` closest to the unknown ``key`` (difflib over dotted keys, one under the
    same parent first), or None: for "did you mean" (:func:`.preflight.nearest_key`)."""
    from .preflight import nearest_key as nearest

    return nearest(key, keys)


def plain(obj: Any) -> Any:
    """A typed config (or part of one) as plain containers: for summary.json and checkpoints."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: plain(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, DictConfig) or OmegaConf.is_config(obj):
        return OmegaConf.to_container(obj, resolve=True)
    if isinstance(obj, dict):
        return {k: plain(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [plain(v) for v in obj]
    return obj
