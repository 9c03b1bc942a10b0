"""Torch networks of the perception service (all trained from scratch, nothing downloaded)."""

from .regressors import MeanEnsemble, ResNetRegressor, resnet1d_spectral, resnet50_height
from .tip import TipDetection, TipDetector, decode, detector_loss
from .unet import UNetResNet34

__all__ = [
    "MeanEnsemble",
    "ResNetRegressor",
    "TipDetection",
    "TipDetector",
    "UNetResNet34",
    "decode",
    "detector_loss",
    "resnet1d_spectral",
    "resnet50_height",
]
