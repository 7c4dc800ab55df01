"""Deployment: TorchScript / ONNX export of a recogniser, artefact loading, online detection."""
from .bridge import (Recogniser, as_recogniser, compose, from_network, load_any_checkpoint, load_tracks,
                     recognition_tracks, train_recogniser)
from .export import (OnnxDetector, export, export_onnx, export_torchscript, load_detector, load_torchscript,
                     read_metadata)
from .streaming import Detector, Feature, StreamingDecoder, segments_of

__all__ = ["Detector", "Feature", "OnnxDetector", "Recogniser", "StreamingDecoder", "as_recogniser", "compose",
           "export", "from_network", "load_any_checkpoint", "load_tracks", "recognition_tracks", "export_onnx", "export_torchscript", "load_detector", "load_torchscript", "read_metadata",
           "segments_of", "train_recogniser"]
