"""Connected recognition with HMM2s: grammar, composite network, decoding, embedded training,
scoring and the paper's experiments (see docs/recognition.md)."""

from .decode import RecognizedSegment, Recognition, beam_viterbi, recognize, recognize_run
from .embedded import EmbeddedResult, embedded_fit, label_sequence
from .grammar import Grammar, GrammarError, estimate_edges, parse_grammar, sequence_grammar
from .network import ConcatEmission, Network, compile_network
from .scoring import AlignedPair, Event, ScoreTable, align, events_from_segments, score

__all__ = [
    "AlignedPair",
    "ConcatEmission",
    "EmbeddedResult",
    "Event",
    "Grammar",
    "GrammarError",
    "Network",
    "RecognizedSegment",
    "Recognition",
    "ScoreTable",
    "align",
    "beam_viterbi",
    "compile_network",
    "embedded_fit",
    "estimate_edges",
    "events_from_segments",
    "label_sequence",
    "parse_grammar",
    "recognize",
    "recognize_run",
    "score",
    "sequence_grammar",
]
