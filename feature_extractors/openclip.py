"""``open_clip``: segment embeddings from an open_clip image-text model.

The model is ``open_clip.create_model_and_transforms(model, pretrained=pretrained)``:

* ``model`` a built-in architecture name (default ``ViT-B-32``) with ``pretrained`` a tag (default
  ``openai``; needs the Hub or its cache) or a checkpoint file; ``pretrained="none"`` gives random
  weights (recorded in the provenance, warned about);
* or a local directory (``/path/dir`` or ``local-dir:/path/dir``) holding open_clip's own
  ``open_clip_config.json`` (``{"model_cfg": {...}, "preprocess_cfg": {...}}``) and a checkpoint
  (``open_clip_model.safetensors`` or ``open_clip_pytorch_model.bin``) — open_clip's ``local-dir:``
  schema, how the tests load a tiny model offline (``pretrained`` is then ignored);
* or ``hf-hub:org/repo``.

* ``video``: ``frames`` frames per segment (default 8, ``uniform-centers`` sampling), the model's
  own eval transform per frame (resize, centre crop, normalise), ``encode_image``; frame embeddings
  are L2-normalised, mean-pooled over the segment and L2-normalised again.
* ``text``: ``step_description`` (falling back to ``step_name``) with open_clip's bundled tokenizer
  for the model (``open_clip.get_tokenizer``, offline), ``encode_text``, L2-normalised.
* ``video+text``: ``concat(video, text)`` of the two unit vectors.

There is no video-conditioned text in CLIP; ``text_conditioned_on_video`` is refused.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import numpy as np

from feature_extractors.base import register
from feature_extractors.video import VideoModelExtractor, first_line, l2_normalise, weights_sha256
from pipeline.core.errors import LatmosConfigError

__all__ = ["OpenCLIPFeatures", "DEFAULT_MODEL", "DEFAULT_PRETRAINED", "resolve_model_name"]

DEFAULT_MODEL = "ViT-B-32"
DEFAULT_PRETRAINED = "openai"
log = logging.getLogger(__name__)


def resolve_model_name(model: str) -> str:
    """A plain directory path becomes open_clip's ``local-dir:`` identifier."""
    if ":" not in model.split("/")[0] and Path(model).is_dir():
        return f"local-dir:{model}"
    return model


class _OpenClipPreprocess:
    """Picklable: frames ``uint8 [T, H, W, 3]`` -> ``[T, 3, h, w]`` with open_clip's eval transform."""

    def __init__(self, transform: Any) -> None:
        self.transform = transform

    def __call__(self, frames: np.ndarray) -> Any:
        import torch
        from PIL import Image

        return torch.stack([self.transform(Image.fromarray(f)) for f in frames])


@register("open_clip")
class OpenCLIPFeatures(VideoModelExtractor):
    """open_clip video / text / video+text segment embeddings (module docstring)."""

    def __init__(self, model: str = DEFAULT_MODEL, pretrained: str | None = DEFAULT_PRETRAINED,
                 modality: str = "video", device: str = "auto", batch_size: int = 16, precision: str = "fp32",
                 num_workers: int = 0, frames: int | None = None, text_conditioned_on_video: bool = False,
                 video_source: str = "auto", seek_gap_s: float = 1.0, worker_start: str = "forkserver") -> None:
        if text_conditioned_on_video:
            raise LatmosConfigError("open_clip has no video-conditioned text embedding "
                                    "(text_conditioned_on_video is an xclip option)")
        super().__init__(model, modality, device, batch_size, precision, num_workers, frames, False,
                         video_source, seek_gap_s, worker_start)
        self.pretrained = None if pretrained is None or str(pretrained).lower() in ("", "none", "random") else pretrained

    def _load(self) -> None:
        import open_clip

        name = resolve_model_name(self.model_name)
        self.local = name.startswith("local-dir:")
        pretrained = None if (self.local or name.startswith("hf-hub:")) else self.pretrained
        if pretrained is None and not self.local and not name.startswith("hf-hub:"):
            log.warning("open_clip %s without pretrained weights: embeddings come from a random model", name)
        try:
            model, _, preprocess = open_clip.create_model_and_transforms(name, pretrained=pretrained)
            self.tokenizer = open_clip.get_tokenizer(name) if self.modality != "video" else None
        except (RuntimeError, ValueError, OSError) as e:
            raise LatmosConfigError(f"open_clip: cannot load model {self.model_name!r} "
                                    f"(pretrained={pretrained!r}): {first_line(e)}") from None
        self.weights_sha256 = weights_sha256(model)
        self.transform_repr = repr(preprocess)
        self.preprocess = _OpenClipPreprocess(preprocess)
        with_dim = getattr(model, "embed_dim", None) or getattr(getattr(model, "text_projection", None), "shape",
                                                                  [None, None])[-1]
        if not with_dim:
            import torch

            with torch.inference_mode():
                with_dim = model.encode_text(open_clip.get_tokenizer(name)(["x"])).shape[-1]
        self.dim_single = int(with_dim)
        self.model = model.to(device=self.device, dtype=self.torch_dtype).eval()

    def _model_provenance(self) -> dict[str, Any]:
        name = resolve_model_name(self.model_name)
        shown = f"local-dir:{Path(name.split(':', 1)[1]).name}" if self.local else name
        pre = Path(self.pretrained).name if self.pretrained and Path(self.pretrained).is_file() else self.pretrained
        return {"model": shown, "pretrained": None if (self.local or name.startswith("hf-hub:")) else pre,
                "weights_sha256": self.weights_sha256, "preprocessing": self.transform_repr,
                "frame_pooling": "mean of L2-normalised frame embeddings, L2-normalised"}

    def _pooling(self) -> str:
        return "frame-mean"

    def _encode_video(self, pixels: Any) -> np.ndarray:
        import torch

        b, t = pixels.shape[:2]
        with torch.inference_mode():
            x = pixels.to(device=self.device, dtype=self.torch_dtype, non_blocking=True).flatten(0, 1)
            f = torch.nn.functional.normalize(self.model.encode_image(x).float(), dim=-1)
            return l2_normalise(f.view(b, t, -1).mean(dim=1))

    def _encode_text(self, texts: list[str]) -> np.ndarray:
        import torch

        with torch.inference_mode():
            return l2_normalise(self.model.encode_text(self.tokenizer(texts).to(self.device)))
