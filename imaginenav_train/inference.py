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

Speed without changing a bit (measured on the 2-core machine: docs/agent.md):

* on the CPU the backbone runs in the channels-last memory layout (about twice as fast on one core
  at 64 px; the same features to the bit, batch sizes 1..64: ``tests/test_agent_features.py``);
* ``prefetch(rgb)`` encodes, in ONE forward pass, images that later calls will ask for (the agent
  hands it the memory's waiting frames together with the imagined views the planner compares with
  them). ResNet-18 at 64 px streams its 44 MB of weights once per pass, so one pass of 14 images
  costs far less than passes of 8 and 6. The features of an image are the same to the bit in every
  batch of two or more images, wherever it sits in it, but not in a batch of one (another kernel);
  so a later call takes a prefetched feature only where it would itself have run a batch of two or
  more (any image it still lacks is then encoded in a batch of two or more, repeated if need be),
  and runs a lone image alone, as before. Each call computes what it computed before; prefetching
  changes the cost only.
"""

from __future__ import annotations

import numpy as np

from imaginenav_data.errors import UserError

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
    statistics; default 0 / 1, i.e. the model's raw output), ``dtheta_head`` / ``dtheta_classes``
    (a classification head for dtheta: the class values in radians).
    """

    def __init__(self, model, config: dict | None = None, device="cpu", int8_state: dict | None = None,
                 int8_where: str = "int8 calibration"):
        import torch

        config = dict(config or {})
        self.config = config
        self.device = torch.device(device)
        from imaginenav_train.int8 import PRECISIONS

        self.precision = config.get("precision", "fp32")
        if self.precision not in PRECISIONS:
            raise UserError(f"precision {self.precision!r}: unknown (known: {', '.join(PRECISIONS)})")
        if self.precision == "int8" and self.device.type != "cpu":
            raise UserError(f"--device {self.device}: an int8 Where2Imagine run runs on the CPU only "
                            "(use its float32 source run on an accelerator)")
        # channels-last on the CPU: the same features, to the bit, in about half the time (see the module doc);
        # elsewhere (CUDA picks its kernels by layout) the layout stays as it was
        self._layout = torch.channels_last if self.device.type == "cpu" else torch.contiguous_format
        self.model = model.to(self.device).eval().to(memory_format=self._layout)
        self.input_size = int(config.get("input_size", DEFAULT_INPUT_SIZE))
        self.image_mean = tuple(config.get("image_mean", IMAGE_MEAN))
        self.image_std = tuple(config.get("image_std", IMAGE_STD))
        self.target_mean = np.asarray(config.get("target_mean", (0.0, 0.0, 0.0)), dtype=np.float64)
        self.target_std = np.asarray(config.get("target_std", (1.0, 1.0, 1.0)), dtype=np.float64)
        self.dtheta_head = config.get("dtheta_head", "mse")
        self.dtheta_classes = (np.asarray(config["dtheta_classes"], np.float64) if self.dtheta_head == "classes"
                               else None)
        self._cache: dict | None = None
        self._cache_max = 0
        self._prefetched: dict = {}  # key -> features from a batch of two or more (see prefetch)
        self.cache_hits = 0
        self.cache_misses = 0
        self.prefetch_used = 0
        # an int8 run (`imaginenav train quantize`): the backbone quantized (fbgemm), the head float32
        self._int8 = None
        if self.precision == "int8":
            from imaginenav_train.int8 import int8_backbone

            if int8_state is None:
                raise ValueError("precision int8: int8_state (the calibration statistics) is required")
            self._int8 = int8_backbone(self.model, int8_state, where=int8_where)

    @classmethod
    def from_checkpoint(cls, path, device="cpu") -> "Where2ImaginePredictor":
        import torch

        from imaginenav_train.checkpoints import load_checkpoint, read_checkpoint_meta

        weights, meta = read_checkpoint_meta(path, kind="where2imagine")
        state, where = None, "int8 calibration"
        if meta["config"].get("precision") == "int8":
            from imaginenav_train.int8 import load_calibration

            if torch.device(device).type != "cpu":
                raise UserError(f"{weights.parent}: an int8 Where2Imagine run runs on the CPU only, not on {device} "
                                "(use its float32 source run there)")
            state, cal_path = load_calibration(weights, meta["config"])
            where = str(cal_path)
        model, config = load_checkpoint(path, kind="where2imagine", device=device)
        return cls(model, config, device=device, int8_state=state, int8_where=where)

    # -- the per-image feature cache
    def enable_cache(self, max_items: int = 2048) -> None:
        """Memoise backbone features per image (see the module doc); ``max_items`` bounds it."""
        self._cache = {}
        self._cache_max = int(max_items)
        self._prefetched = {}

    def clear_cache(self) -> None:
        if self._cache is not None:
            self._cache.clear()
        self._prefetched.clear()

    def _encode(self, small: np.ndarray):
        """(N, 512) float32 features of resized uint8 images, one forward pass (channels-last on the CPU)."""
        from imaginenav_train.models import backbone_features

        x = to_tensor(small, self.image_mean, self.image_std).to(self.device)
        if self._int8 is not None:
            return self._int8(x).float()
        return backbone_features(self.model, x.contiguous(memory_format=self._layout)).float()

    def _keys(self, small: np.ndarray) -> list[bytes]:
        import hashlib

        return [hashlib.blake2b(im.tobytes(), digest_size=16).digest() for im in small]

    def prefetch(self, rgb) -> int:
        """Encode ``rgb`` (N, H, W, 3) uint8 in one forward pass for later :meth:`predict` / :meth:`embed`
        calls (only with the cache on; images cached or prefetched already are skipped; nothing runs for
        fewer than two new images; and only on the CPU, where batches of two or more are known to agree to the
        bit). Returns how many images were encoded."""
        if self._cache is None or self.device.type != "cpu":
            return 0
        import torch

        small = resize_batch(check_rgb_batch(rgb), self.input_size)
        new: dict[bytes, int] = {}
        for i, k in enumerate(self._keys(small)):
            if k not in self._cache and k not in self._prefetched and k not in new:
                new[k] = i
        if len(new) < 2 or len(self._cache) + len(self._prefetched) + len(new) > self._cache_max:
            return 0
        with torch.inference_mode():
            feats = self._encode(small[list(new.values())]).cpu()
        for k, f in zip(new, feats):
            self._prefetched[k] = f
        return len(new)

    def _features(self, rgb):
        """(N, 512) float32 torch features of a uint8 batch; cached images are not encoded again."""
        import torch

        small = resize_batch(check_rgb_batch(rgb), self.input_size)
        if self._cache is None:
            return self._encode(small)
        keys = self._keys(small)
        missing = [i for i, k in enumerate(keys) if k not in self._cache]
        self.cache_hits += len(keys) - len(missing)
        self.cache_misses += len(missing)
        if missing:
            if len(missing) == 1:  # a batch of one: its own kernel, run as always
                feats = self._encode(small[missing]).cpu()
            else:  # a batch of two or more: a prefetched feature is the same to the bit
                feats = [self._prefetched.pop(keys[i], None) for i in missing]
                self.prefetch_used += sum(f is not None for f in feats)
                todo = [j for j, f in enumerate(feats) if f is None]
                if todo:
                    rows = [missing[j] for j in todo]
                    if len(rows) == 1:  # still a batch of two (the image twice), as the whole call would be
                        rows = rows * 2
                    enc = self._encode(small[rows]).cpu()
                    for j, f in zip(todo, enc):
                        feats[j] = f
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
        return self.decode_head(out)

    def decode_head(self, out: np.ndarray) -> np.ndarray:
        """The head's raw (N, 3) or (N, 2 + K) outputs -> (N, 3) (dx m, dy m, dtheta rad): de-standardised, and
        with a classification head (``dtheta_head: classes``) dtheta the value of the most likely class."""
        out = np.asarray(out, np.float64)
        if self.dtheta_classes is None:
            return out * self.target_std + self.target_mean
        res = np.empty((len(out), 3))
        res[:, :2] = out[:, :2] * self.target_std[:2] + self.target_mean[:2]
        res[:, 2] = self.dtheta_classes[np.argmax(out[:, 2:], axis=1)]
        return res

    def embed(self, rgb) -> np.ndarray:
        """(N, H, W, 3) uint8 -> (N, 512) float32 pooled backbone features, one forward pass."""
        import torch

        with torch.inference_mode():
            return self._features(rgb).cpu().numpy()
