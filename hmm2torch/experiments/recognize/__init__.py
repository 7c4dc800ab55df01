"""The recognition job in stages (``pipeline`` composes them):

=========  =====================================================  ==========================
stage      function (module)                                      result
=========  =====================================================  ==========================
data       ``prepare_data(cfg, cache, fold)`` (data)               :class:`JobData`
train      ``train_place_models(cfg, data, cache, ctx)`` (train)   :class:`PlaceModels`
select     ``validation_grid`` + ``select_point`` (select)         :class:`OperatingPoint`
compile    ``compile_networks(models, penalty, scale)`` (compile)  ``{track: Network}``
decode     ``decode_runs(networks, data, runs, decode)`` (decode)  ``{track: [segments]}``
evaluate   ``evaluate_test(cfg, data, models, point)`` (evaluate)  :class:`TestResult`
report     ``run_summary``, ``log_tensorboard``, ``save_checkpoint``,  files in the run folder
           ``write_report`` (report)
=========  =====================================================  ==========================

The hybrid job (:mod:`hmm2torch.experiments.hybrid`) runs the same data, decode, evaluate and
report stages around its own train stage.
"""

from .data import (
    JobData,
    TrackFeatures,
    load_corpus,
    place_models,
    prepare_data,
    resolve_data_path,
    split_in_time,
    wall_following_corpus,
)
from .evaluate import TestResult, evaluate_test, frame_accuracy, score_runs
from .data import REPO_ROOT
from .pipeline import RunResult, SeedsResult, SelectionResult, run, run_experiment, run_folds, run_seeds, run_single
from .select import OperatingPoint
from .train import PlaceModels, TrackModels, train_place_models, train_track_models

__all__ = [
    "REPO_ROOT",
    "JobData",
    "TrackFeatures",
    "load_corpus",
    "place_models",
    "prepare_data",
    "resolve_data_path",
    "split_in_time",
    "wall_following_corpus",
    "TestResult",
    "evaluate_test",
    "frame_accuracy",
    "score_runs",
    "RunResult",
    "SeedsResult",
    "SelectionResult",
    "run",
    "run_experiment",
    "run_folds",
    "run_seeds",
    "run_single",
    "OperatingPoint",
    "PlaceModels",
    "TrackModels",
    "train_place_models",
    "train_track_models",
]
