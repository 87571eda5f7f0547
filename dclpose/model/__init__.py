"""model: the DCL-Net network (torch), its config, losses and geometry helpers.

Checkpoints: ``dclpose.model.checkpoint``. Training and export import this package; serving never
does (it runs the exported ONNX graphs).
"""

from .config import DCLConfig, TrainConfig
from .losses import dcl_loss
from .network import DCLNet

__all__ = ["DCLConfig", "DCLNet", "TrainConfig", "dcl_loss"]
