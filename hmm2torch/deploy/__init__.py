"""Deployment: TorchScript / ONNX export of a recogniser, artefact loading, online detection.

``host`` (the online host of both runtimes) imports numpy only; it is also copied beside every
export as ``detector_host.py``."""

from .bridge import Recogniser, as_recogniser, from_network, load_any_checkpoint, load_tracks, recognition_tracks
from .export import export, export_onnx, export_torchscript
from .host import (
    Alarm,
    FaultAlarm,
    Feature,
    ModuleDetector,
    OddsAlarm,
    OnlineDetector,
    OnnxDetector,
    load_detector,
    load_torchscript,
    read_metadata,
)
from .streaming import Detector, StreamingDecoder, segments_of

__all__ = [
    "Alarm",
    "Detector",
    "FaultAlarm",
    "Feature",
    "ModuleDetector",
    "OddsAlarm",
    "OnlineDetector",
    "OnnxDetector",
    "Recogniser",
    "StreamingDecoder",
    "as_recogniser",
    "export",
    "export_onnx",
    "export_torchscript",
    "from_network",
    "load_any_checkpoint",
    "load_detector",
    "load_torchscript",
    "load_tracks",
    "read_metadata",
    "recognition_tracks",
    "segments_of",
]
