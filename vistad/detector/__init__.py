"""The learned robot detector: offline Ultralytics environment, training, export and CLI.

Nothing here is imported by the daemon: the ``yolo`` detector plugin
(:mod:`vistad.plugins.detectors.yolo`) runs the exported ONNX model through onnxruntime and only
imports torch/ultralytics for its optional ``ultralytics`` backend. Training and export need the
``train`` extra (torch, torchvision, ultralytics, onnx, onnxslim).
"""

from pathlib import Path

#: Folder of the models that ship with the package (``vistad/data/models``).
MODELS_DIR = Path(__file__).resolve().parent.parent / "data" / "models"

#: The shipped robot detector (ONNX, one class "robot").
DEFAULT_ONNX_MODEL = MODELS_DIR / "robot_yolo.onnx"

__all__ = ["MODELS_DIR", "DEFAULT_ONNX_MODEL"]
