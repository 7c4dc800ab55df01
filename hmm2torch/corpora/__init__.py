"""Robot sensor corpora: data model, on-disk format, validation, datasets, loaders, plots, summaries."""

from hmm2torch.corpora.core import (
    Corpus,
    CorpusError,
    Run,
    Segment,
    SensorSpec,
    fill_track,
    segments_from_frame_labels,
    side_sensor_indices,
)
from hmm2torch.corpora.datasets import PaddedBatch, RunDataset, SegmentDataset, pad_collate
from hmm2torch.corpora.io import CorpusFormatError, export_htk_labels, read_corpus, read_htk_labels, write_corpus
from hmm2torch.corpora.summary import corpus_summary, format_summary
from hmm2torch.corpora.validate import Issue, validate_corpus, validate_path

__all__ = [
    "Corpus",
    "CorpusError",
    "CorpusFormatError",
    "Issue",
    "PaddedBatch",
    "Run",
    "RunDataset",
    "Segment",
    "SegmentDataset",
    "SensorSpec",
    "corpus_summary",
    "export_htk_labels",
    "fill_track",
    "format_summary",
    "pad_collate",
    "read_corpus",
    "read_htk_labels",
    "segments_from_frame_labels",
    "validate_corpus",
    "side_sensor_indices",
    "validate_path",
    "write_corpus",
]
