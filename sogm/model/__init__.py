"""The 2D half of the SOGM network: projection, U-Net, propagation, the full SOGMNet and its loss."""

from sogm.model.config import (
                                BackboneConfig,
                                LossConfig,
                                Net2DConfig,
                                SOGMConfig,
                                TrainConfig,
                                paper_config,
                                preset,
                                small_config,
)
from sogm.model.losses import SOGMLoss, merged_target, propagation_mask
from sogm.model.network import SOGMNet, SOGMOutput
from sogm.model.projection import grid_cells, project_max
from sogm.model.propagation import Propagation
from sogm.model.unet import ResNetBlock2D, UNet2D

__all__ = ["BackboneConfig", "LossConfig", "Net2DConfig", "SOGMConfig", "TrainConfig", "paper_config", "preset",
           "small_config", "SOGMLoss", "merged_target", "propagation_mask", "SOGMNet", "SOGMOutput", "grid_cells",
           "project_max", "Propagation", "ResNetBlock2D", "UNet2D"]
