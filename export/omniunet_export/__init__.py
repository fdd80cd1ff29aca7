"""omniunet-export: the published OmniUnet in PyTorch and its verified ONNX export.

Workstation side of omniunet-edge; needs the ``export`` extra (torch, onnx, onnxscript).
"""

__version__ = "0.1.0"
