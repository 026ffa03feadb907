"""Where2Imagine inference for the agent: RGB views in, waypoints (dx, dy, dtheta) out.

``Where2ImaginePredictor.from_checkpoint(RUN)`` loads a trained model (kind-checked, no
unpickling); ``predict(rgb)`` maps a batch of uint8 RGB views of any size to de-standardised
targets in metres and radians (dx lateral + right, dy forward, dtheta + left, in the view's
frame); ``embed(rgb)`` returns the 512-d pooled backbone features. Each call is one forward pass
over the whole batch (a 6-view panorama is one batch).

``enable_cache()`` memoises the backbone features per input image (keyed by a hash of the resized
pixels): the agent's imagination, memory and planner all run the same backbone, often on the same
image (the current frame is panorama view 0; two turns permute the panorama; a looping agent sees
the same views again), so each distinct image is encoded once. ``predict`` is ``fc`` on those
features, the same computation as the model's forward. The agent clears the cache every episode, so
results never depend on which episodes a worker ran before.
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
        self._cache: dict | None = None
        self._cache_max = 0
        self.cache_hits = 0
        self.cache_misses = 0

    @classmethod
    def from_checkpoint(cls, path, device="cpu") -> "Where2ImaginePredictor":
        from imaginenav_train.checkpoints import load_checkpoint

        model, config = load_checkpoint(path, kind="where2imagine", device=device)
        return cls(model, config, device=device)

    # -- the per-image feature cache
    def enable_cache(self, max_items: int = 2048) -> None:
        """Memoise backbone features per image (see the module doc); ``max_items`` bounds it."""
        self._cache = {}
        self._cache_max = int(max_items)

    def clear_cache(self) -> None:
        if self._cache is not None:
            self._cache.clear()

    def _features(self, rgb):
        """(N, 512) float32 torch features of a uint8 batch; cached images are not encoded again."""
        import torch

        from imaginenav_train.models import backbone_features

        small = resize_batch(check_rgb_batch(rgb), self.input_size)
        if self._cache is None:
            x = to_tensor(small, self.image_mean, self.image_std).to(self.device)
            return backbone_features(self.model, x).float()
        import hashlib

        keys = [hashlib.blake2b(im.tobytes(), digest_size=16).digest() for im in small]
        missing = [i for i, k in enumerate(keys) if k not in self._cache]
        self.cache_hits += len(keys) - len(missing)
        self.cache_misses += len(missing)
        if missing:
            x = to_tensor(small[missing], self.image_mean, self.image_std).to(self.device)
            feats = backbone_features(self.model, x).float().cpu()
            if len(self._cache) + len(missing) > self._cache_max:
                self._cache.clear()
            for i, f in zip(missing, feats):
                self._cache[keys[i]] = f
        return torch.stack([self._cache[k] for k in keys]).to(self.device)

    def predict(self, rgb) -> np.ndarray:
        """(N, H, W, 3) uint8 -> (N, 3) float64 (dx m, dy m, dtheta rad), one forward pass."""
        import torch

        with torch.inference_mode():
            out = self.model.fc(self._features(rgb)).float().cpu().numpy().astype(np.float64)
        return out * self.target_std + self.target_mean

    def embed(self, rgb) -> np.ndarray:
        """(N, H, W, 3) uint8 -> (N, 512) float32 pooled backbone features, one forward pass."""
        import torch

        with torch.inference_mode():
            return self._features(rgb).cpu().numpy()
