"""Where2Imagine inference for the agent: RGB views in, waypoints (dx, dy, dtheta) out.

``Where2ImaginePredictor.from_checkpoint(RUN)`` loads a trained model (kind-checked, no
unpickling); ``predict(rgb)`` maps a batch of uint8 RGB views of any size to de-standardised
targets in metres and radians (dx lateral + right, dy forward, dtheta + left, in the view's
frame); ``embed(rgb)`` returns the 512-d pooled backbone features. Each call is one forward pass
over the whole batch (a 6-view panorama is one batch).
"""

from __future__ import annotations

import numpy as np

IMAGE_MEAN = (0.485, 0.456, 0.406)
IMAGE_STD = (0.229, 0.224, 0.225)
DEFAULT_INPUT_SIZE = 128


def resize_batch(rgb: np.ndarray, size: int) -> np.ndarray:
    """(N, H, W, 3) uint8 -> (N, size, size, 3) uint8 (area interpolation; unchanged if already that size)."""
    if rgb.shape[1] == size and rgb.shape[2] == size:
        return rgb
    import cv2

    interp = cv2.INTER_AREA if rgb.shape[1] >= size else cv2.INTER_LINEAR
    return np.stack([cv2.resize(im, (size, size), interpolation=interp) for im in rgb])


def to_tensor(rgb: np.ndarray, mean=IMAGE_MEAN, std=IMAGE_STD):
    """(N, H, W, 3) uint8 -> normalised float32 tensor (N, 3, H, W)."""
    import torch

    x = torch.from_numpy(np.ascontiguousarray(rgb)).permute(0, 3, 1, 2).float().div_(255.0)
    m = torch.tensor(mean, dtype=torch.float32).view(1, 3, 1, 1)
    s = torch.tensor(std, dtype=torch.float32).view(1, 3, 1, 1)
    return (x - m) / s


def check_rgb_batch(rgb) -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.shape[0] == 0:
        raise ValueError(f"rgb must be a non-empty (N, H, W, 3) array, got shape {rgb.shape}")
    if rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be uint8, got {rgb.dtype}")
    return rgb


class Where2ImaginePredictor:
    """A Where2Imagine model with its preprocessing and target de-standardisation.

    ``config`` keys used: ``input_size`` (default 128), ``image_mean`` / ``image_std`` (RGB
    normalisation, default ImageNet's), ``target_mean`` / ``target_std`` (the train split's
    statistics; default 0 / 1, i.e. the model's raw output).
    """

    def __init__(self, model, config: dict | None = None, device="cpu"):
        import torch

        config = dict(config or {})
        self.config = config
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.input_size = int(config.get("input_size", DEFAULT_INPUT_SIZE))
        self.image_mean = tuple(config.get("image_mean", IMAGE_MEAN))
        self.image_std = tuple(config.get("image_std", IMAGE_STD))
        self.target_mean = np.asarray(config.get("target_mean", (0.0, 0.0, 0.0)), dtype=np.float64)
        self.target_std = np.asarray(config.get("target_std", (1.0, 1.0, 1.0)), dtype=np.float64)

    @classmethod
    def from_checkpoint(cls, path, device="cpu") -> "Where2ImaginePredictor":
        from imaginenav_train.checkpoints import load_checkpoint

        model, config = load_checkpoint(path, kind="where2imagine", device=device)
        return cls(model, config, device=device)

    def _input(self, rgb):
        rgb = resize_batch(check_rgb_batch(rgb), self.input_size)
        return to_tensor(rgb, self.image_mean, self.image_std).to(self.device)

    def predict(self, rgb) -> np.ndarray:
        """(N, H, W, 3) uint8 -> (N, 3) float64 (dx m, dy m, dtheta rad), one forward pass."""
        import torch

        with torch.inference_mode():
            out = self.model(self._input(rgb)).float().cpu().numpy().astype(np.float64)
        return out * self.target_std + self.target_mean

    def embed(self, rgb) -> np.ndarray:
        """(N, H, W, 3) uint8 -> (N, 512) float32 pooled backbone features, one forward pass."""
        import torch

        from imaginenav_train.models import backbone_features

        with torch.inference_mode():
            return backbone_features(self.model, self._input(rgb)).float().cpu().numpy()
