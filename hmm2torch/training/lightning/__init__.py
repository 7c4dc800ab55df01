"""Lightning integration (one module each: ``data``, ``modules``, ``callbacks``, ``trainer``).

* :class:`PaddedSequenceDataModule` - padded batches ``(x (B, T, D), lengths (B,), labels (B,))``
  of one or several classes; under DDP every process reads its own shard (no sequence is
  repeated, unlike Lightning's DistributedSampler, so EM statistics stay exact).
* :class:`ShardedSequenceDataModule` - sequences read from disk batch by batch, each rank only
  its shard, as many batches on every rank; EM's floors, initialisation and validation from
  statistics summed over the ranks.
* :class:`ClassBatchDataModule` - one training set per class, each padded to its own longest
  sequence (classes may differ in length and feature dimension), served one class per batch.
* :class:`EMModule` - EM with manual optimisation: ``training_step`` accumulates sufficient
  statistics, ``on_train_epoch_end`` all-reduces them across processes and runs the M-step of
  every class model; one epoch = one EM iteration. Each M-step advances the trainer's step
  counter (``trainer.global_step`` = EM iterations done), so ``ModelCheckpoint`` saves after
  every iteration and the metrics reach the loggers at step = iteration. Checkpoints hold the
  parameters after the M-step of their epoch, so a resumed run continues exactly.
* :class:`GradientModule` - maximum-likelihood or MMI training of the unconstrained parameters
  with any torch optimizer (automatic optimisation).
* :func:`build_trainer` - a ``lightning.Trainer`` with a checkpoint callback and a progress bar
  that shows the EM iteration and log-likelihood; :func:`build_checkpoint` and
  :func:`build_early_stopping` - the callbacks of the ``callbacks`` config group.
* :func:`trainer_defaults` - where every Trainer of a job runs (``trainer=ddp`` in the
  recognition job, which fits one Trainer per track and stage).
* :func:`fit_em` - EM of several class models, each on its own padded tensor, through a
  Trainer, returning the :class:`~hmm2torch.training.em.FitResult` list ``fit_many`` returns
  (the recognition job's place models read their segments through a
  :class:`ShardedSequenceDataModule` instead, batch by batch).

Metric names (TensorBoard tags, step = EM iteration): ``train/loglik_per_frame``,
``train/loglik`` (totals), ``train/loglik_per_frame/<class>``, ``train/loglik/<class>``,
``val/loglik_per_frame[/<class>]``, ``train/safeguards/<safeguard>/<class>`` (see
:data:`EM_COUNTERS`); with ``EMModule(scope=...)`` every tag gets the scope after its metric
name (``train/loglik/<scope>/<class>``, totals ``train/loglik/<scope>``). Gradient training logs
``train/loss``, ``train/loglik_per_frame`` and, for MMI, ``train/class_posterior``,
``train/accuracy``.
"""

from .callbacks import PROGRESS_NAMES, EMProgressBar, build_checkpoint, build_early_stopping
from .data import (
    ClassBatchDataModule,
    PaddedSequenceDataModule,
    ShardedSequenceDataModule,
    ShardSampler,
    collate_padded,
)
from .modules import (
    EM_COUNTERS,
    LIGHTNING_EM_OPTIONS,
    EMModule,
    GradientModule,
    advance_step_counter,
    data_log_likelihood,
    log_to_loggers,
)
from .trainer import (
    EqualBatchCounts,
    build_trainer,
    equalise_batches,
    fit_em,
    fit_module,
    quiet_lightning,
    trainer_defaults,
    use_one_log_handler,
)

__all__ = [
    "EM_COUNTERS",
    "LIGHTNING_EM_OPTIONS",
    "PROGRESS_NAMES",
    "ClassBatchDataModule",
    "EMModule",
    "EMProgressBar",
    "EqualBatchCounts",
    "GradientModule",
    "PaddedSequenceDataModule",
    "ShardSampler",
    "ShardedSequenceDataModule",
    "advance_step_counter",
    "build_checkpoint",
    "build_early_stopping",
    "build_trainer",
    "collate_padded",
    "data_log_likelihood",
    "equalise_batches",
    "fit_em",
    "fit_module",
    "log_to_loggers",
    "quiet_lightning",
    "trainer_defaults",
    "use_one_log_handler",
]
