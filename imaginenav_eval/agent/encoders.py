"""Observation encoders for the Selective Foveation Memory: RGB frames in, one embedding per frame out.

``make_encoder(spec)``; every encoder has ``embed(rgb (N, H, W, 3) uint8) -> (N, D) float32``,
``kind``, ``name`` (the spec, for results), ``dim`` and ``thresholds_path`` (where ``imaginenav
memory calibrate`` stores its fitted thresholds next to the weights; None without weights).

Specs:

* ``stats``: cheap image statistics (a 6x6 grid of mean colours and per-channel 8-bin colour
  histograms, centred so that unrelated images are not all similar). No model, for tests and quick
  runs.
* ``w2i:RUN`` (a Where2Imagine run folder or ``.safetensors``): the Where2Imagine ResNet-18
  backbone's 512-d pooled features (``Where2ImaginePredictor.embed``) - the offline default, no
  extra model. ``w2i`` alone takes the checkpoint from ``checkpoint=`` (or a loaded ``predictor=``,
  so the agent's imagination model is reused rather than loaded twice).
* ``dinov2:PATH`` (or a bare PATH that is not a Where2Imagine checkpoint): DINOv2 from LOCAL
  weights through timm - the official ``dinov2_vit{s,b,l,g}14[_reg4]_pretrain.pth`` files, a
  timm ``model.safetensors`` / ``pytorch_model.bin``, or a folder holding one of them. The
  architecture (width, depth, patch, registers, SwiGLU) is read from the weights. The class token
  after the final norm is the embedding, at ``image_size`` (224 by default, a multiple of the patch).
  Nothing is ever downloaded.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from imaginenav_data.errors import UserError

IMAGE_MEAN = (0.485, 0.456, 0.406)
IMAGE_STD = (0.229, 0.224, 0.225)
THRESHOLDS_SUFFIX = ".memory_thresholds.json"


def _check_rgb(rgb) -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.ndim == 3:
        rgb = rgb[None]
    if rgb.ndim != 4 or rgb.shape[-1] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be uint8 (N, H, W, 3), got {rgb.dtype} {rgb.shape}")
    return rgb


class StatsEncoder:
    """Image statistics: 6x6 grid of mean RGB (centred) + per-channel 8-bin histograms (centred)."""

    kind = "stats"
    grid = 6
    bins = 8

    def __init__(self):
        self.name = "stats"
        self.dim = self.grid * self.grid * 3 + 3 * self.bins
        self.thresholds_path = None

    def embed(self, rgb) -> np.ndarray:
        import cv2

        rgb = _check_rgb(rgb)
        out = np.empty((len(rgb), self.dim), np.float32)
        g = self.grid * self.grid * 3
        for i, im in enumerate(rgb):
            small = cv2.resize(im, (self.grid, self.grid), interpolation=cv2.INTER_AREA).astype(np.float32)
            out[i, :g] = (small / 255.0 - 0.5).reshape(-1)
            q = (im.reshape(-1, 3).astype(np.int32) * self.bins) >> 8  # 0..bins-1 per channel
            for c in range(3):
                h = np.bincount(q[:, c], minlength=self.bins).astype(np.float32) / q.shape[0]
                out[i, g + c * self.bins:g + (c + 1) * self.bins] = h - 1.0 / self.bins
        return out


class W2IEncoder:
    """The Where2Imagine backbone's pooled features (512-d)."""

    kind = "w2i"

    def __init__(self, predictor, source: str | None = None):
        self.predictor = predictor
        self.dim = 512
        self.name = f"w2i:{source}" if source else "w2i"
        self.thresholds_path = None
        if source:
            p = Path(source)
            try:
                from imaginenav_train.checkpoints import resolve_checkpoint

                p = resolve_checkpoint(p)
            except (ImportError, UserError):
                pass
            self.thresholds_path = (p.with_name(p.stem + THRESHOLDS_SUFFIX) if p.suffix
                                    else p / ("w2i" + THRESHOLDS_SUFFIX))

    @classmethod
    def from_checkpoint(cls, path, device="cpu") -> "W2IEncoder":
        try:
            from imaginenav_train.inference import Where2ImaginePredictor
        except ImportError as exc:  # pragma: no cover - the training package is part of the toolkit
            raise UserError(f"--memory-encoder w2i: the Where2Imagine predictor is not available ({exc})") from None
        return cls(Where2ImaginePredictor.from_checkpoint(path, device=device), source=str(path))

    def embed(self, rgb) -> np.ndarray:
        return np.asarray(self.predictor.embed(_check_rgb(rgb)), np.float32)


# ------------------------------------------------------------------------------------------ DINOv2

_WEIGHT_NAMES = ("model.safetensors", "pytorch_model.bin", "open_clip_pytorch_model.bin")


def _find_weights(path: Path) -> Path:
    if path.is_file():
        return path
    if path.is_dir():
        for n in _WEIGHT_NAMES:
            if (path / n).is_file():
                return path / n
        cands = sorted([*path.glob("*.safetensors"), *path.glob("*.pth"), *path.glob("*.pt")])
        if len(cands) == 1:
            return cands[0]
        if cands:
            raise UserError(f"{path}: several weight files ({', '.join(c.name for c in cands)}); name one")
        raise UserError(f"{path}: no DINOv2 weights in this folder (model.safetensors, pytorch_model.bin or *.pth)")
    raise UserError(f"{path}: no such file or folder (--memory-encoder wants local DINOv2 weights)")


def _load_state(file: Path) -> dict:
    import torch

    try:
        if file.suffix == ".safetensors":
            from safetensors.torch import load_file

            state = load_file(str(file), device="cpu")
        else:
            state = torch.load(str(file), map_location="cpu", weights_only=True)
    except Exception as exc:  # any unreadable file is the user's input problem
        from imaginenav_data.errors import first_line

        raise UserError(f"{file}: unreadable weights ({first_line(exc)})") from None
    if isinstance(state, dict):
        for k in ("model", "state_dict", "teacher"):
            if k in state and isinstance(state[k], dict):
                state = state[k]
    if not isinstance(state, dict) or not all(hasattr(v, "shape") for v in state.values()):
        raise UserError(f"{file}: not a state dict of tensors")
    # the DINOv2 training checkpoints nest the backbone (teacher.backbone.*)
    for pre in ("backbone.", "module.backbone.", "teacher.backbone."):
        if any(k.startswith(pre) for k in state):
            state = {k[len(pre):]: v for k, v in state.items() if k.startswith(pre)}
    return state


def dinov2_arch(state: dict, where: str = "weights") -> dict:
    """timm ``VisionTransformer`` arguments read from a DINOv2 state dict."""
    need = ("cls_token", "pos_embed", "patch_embed.proj.weight")
    missing = [k for k in need if k not in state]
    if missing:
        raise UserError(f"{where}: not DINOv2 / ViT weights (no {', '.join(missing)})")
    dim = int(state["cls_token"].shape[-1])
    patch = int(state["patch_embed.proj.weight"].shape[-1])
    depth = 1 + max(int(k.split(".")[1]) for k in state if k.startswith("blocks."))
    regs = 0
    for k in ("register_tokens", "reg_token"):
        if k in state:
            regs = int(state[k].shape[1])
    n_pos = int(state["pos_embed"].shape[1])
    no_embed_class = "reg_token" in state  # timm's own layout of register models
    grid_tokens = n_pos if no_embed_class else n_pos - 1
    grid = int(round(grid_tokens ** 0.5))
    if grid * grid != grid_tokens:
        raise UserError(f"{where}: position embedding of {n_pos} tokens is not a square grid")
    heads = max(1, dim // 64)
    args = dict(img_size=grid * patch, patch_size=patch, embed_dim=dim, depth=depth, num_heads=heads,
                num_classes=0, global_pool="token", dynamic_img_size=True)
    if any(k.endswith("ls1.gamma") for k in state):
        args["init_values"] = 1e-5
    if regs:
        args["reg_tokens"] = regs
        args["no_embed_class"] = True
    if any(".mlp.w12." in k for k in state) or any(".mlp.fc1_g." in k for k in state):
        raise UserError(f"{where}: SwiGLU (ViT-g) DINOv2 weights are not supported; use ViT-S/B/L")
    fc1 = state.get("blocks.0.mlp.fc1.weight")
    if fc1 is not None:
        args["mlp_ratio"] = float(fc1.shape[0]) / dim
    return args


class DINOv2Encoder:
    """DINOv2 (timm VisionTransformer) from local weights; the class token is the embedding."""

    kind = "dinov2"

    def __init__(self, path, *, image_size: int = 224, device: str = "cpu", batch: int = 32):
        try:
            import timm  # noqa: F401
            from timm.models.vision_transformer import VisionTransformer, checkpoint_filter_fn
        except ImportError:
            raise UserError("--memory-encoder dinov2: needs the timm package (pip install timm)") from None
        import torch

        path = Path(path)
        file = _find_weights(path)
        state = _load_state(file)
        args = dinov2_arch(state, str(file))
        model = VisionTransformer(**args)
        try:
            converted = checkpoint_filter_fn(dict(state), model)
            converted = {k: v for k, v in converted.items() if not k.startswith("head.")}
            model.load_state_dict(converted, strict=True)
        except (RuntimeError, KeyError, ValueError) as exc:
            from imaginenav_data.errors import first_line

            raise UserError(f"{file}: weights do not fit a DINOv2 ViT ({first_line(exc)})") from None
        patch = args["patch_size"]
        if image_size % patch:
            raise UserError(f"--memory-encoder image size {image_size} is not a multiple of the patch size {patch}")
        self.model = model.to(device).eval()
        self.device = torch.device(device)
        self.image_size = int(image_size)
        self.batch = int(batch)
        self.dim = args["embed_dim"]
        self.arch = args
        self.name = f"dinov2:{path}"
        self.thresholds_path = file.with_name(file.stem + THRESHOLDS_SUFFIX)

    def embed(self, rgb) -> np.ndarray:
        import torch
        import torch.nn.functional as F

        rgb = _check_rgb(rgb)
        out = []
        mean = torch.tensor(IMAGE_MEAN).view(1, 3, 1, 1)
        std = torch.tensor(IMAGE_STD).view(1, 3, 1, 1)
        with torch.inference_mode():
            for i in range(0, len(rgb), self.batch):
                x = torch.from_numpy(np.ascontiguousarray(rgb[i:i + self.batch])).permute(0, 3, 1, 2).float() / 255.0
                if x.shape[-2:] != (self.image_size, self.image_size):
                    x = F.interpolate(x, size=(self.image_size, self.image_size), mode="bicubic", align_corners=False,
                                      antialias=True).clamp_(0, 1)
                x = ((x - mean) / std).to(self.device)
                out.append(self.model(x).float().cpu().numpy())
        return np.concatenate(out).astype(np.float32)


# ---------------------------------------------------------------------------------------- factory


def make_encoder(spec: str, *, checkpoint=None, predictor=None, device: str = "cpu", image_size: int = 224):
    """An encoder for ``spec`` (``stats`` | ``w2i[:RUN]`` | ``dinov2:PATH`` | PATH); see the module doc."""
    spec = str(spec).strip()
    if spec == "stats":
        return StatsEncoder()
    if spec == "w2i" or spec.startswith("w2i:"):
        source = spec[4:] or None  # "w2i" alone: None
        if predictor is not None and source is None:
            return W2IEncoder(predictor, source=str(checkpoint) if checkpoint else None)
        source = source or (str(checkpoint) if checkpoint else None)
        if source is None:
            raise UserError("--memory-encoder w2i: needs a Where2Imagine checkpoint (w2i:RUN or --w2i RUN)")
        return W2IEncoder.from_checkpoint(source, device=device)
    if spec.startswith("dinov2:"):
        return DINOv2Encoder(spec[len("dinov2:"):], image_size=image_size, device=device)
    if spec and Path(spec).exists():
        p = Path(spec)
        if _is_w2i_checkpoint(p):
            return W2IEncoder.from_checkpoint(p, device=device)
        return DINOv2Encoder(p, image_size=image_size, device=device)
    raise UserError(f"--memory-encoder: unknown encoder {spec!r} (stats, w2i:RUN, dinov2:PATH or a local weights path)")


def _is_w2i_checkpoint(p: Path) -> bool:
    import json

    meta = p.with_suffix(".json") if p.suffix == ".safetensors" else None
    if p.is_dir():
        meta = next((p / f"{n}.json" for n in ("best", "last") if (p / f"{n}.json").is_file()), None)
    if meta is None or not meta.is_file():
        return False
    try:
        return json.loads(meta.read_text()).get("kind") == "where2imagine"
    except (OSError, ValueError, AttributeError):
        return False
