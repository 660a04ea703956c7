"""``xclip``: segment embeddings from Hugging Face transformers' ``XCLIPModel``.

``--model`` is a Hub id (default ``microsoft/xclip-base-patch32``) or a local directory written by
``save_pretrained`` (model + processor: ``config.json``, ``model.safetensors``, the tokenizer and
``processor_config.json`` / ``preprocessor_config.json``), which is how the tests run offline.

* ``video``: the model's ``num_frames`` frames per segment (``uniform-centers`` sampling, see
  :mod:`feature_extractors.video`), the checkpoint's own image processor (VideoMAE: resize the
  shortest edge, centre crop, rescale, normalise), ``get_video_features(...).pooler_output``
  (transformers 5; a plain tensor in 4.x), L2-normalised — equal to ``XCLIPModel(...).video_embeds``.
* ``text``: ``step_description`` (falling back to ``step_name``), tokenised to the model's context
  length with padding to that length (batch-independent shapes), ``get_text_features``,
  L2-normalised. This text embedding is **not** conditioned on the video.
* ``video+text`` ("VL"): ``concat(video, text)`` of the two unit vectors, ``2 x projection_dim``.
* ``text_conditioned_on_video=True``: the reference's variant — the full forward's ``text_embeds``,
  where X-CLIP's prompt generator adds the segment's own video features to its text embedding.
  Risky: the ground-truth step text is then mixed with the clip it labels, so a classifier can
  read the label back from a "video" feature and evaluation leaks; use it only to reproduce the
  reference.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from feature_extractors.base import register
from feature_extractors.video import VideoModelExtractor, first_line, l2_normalise, weights_sha256
from pipeline.core.errors import LatmosConfigError

__all__ = ["XCLIPFeatures", "DEFAULT_MODEL"]

DEFAULT_MODEL = "microsoft/xclip-base-patch32"


def _emb(out: Any) -> Any:
    """transformers 4.x returns a tensor, 5.x a ``BaseModelOutputWithPooling``."""
    import torch

    return out if isinstance(out, torch.Tensor) else out.pooler_output


class _HFVideoPreprocess:
    """Picklable: frames ``uint8 [T, H, W, 3]`` -> ``float32 [T, 3, h, w]`` with an HF image processor."""

    def __init__(self, image_processor: Any) -> None:
        self.image_processor = image_processor

    def __call__(self, frames: np.ndarray) -> Any:
        return self.image_processor([list(frames)], return_tensors="pt")["pixel_values"][0]


@register("xclip")
class XCLIPFeatures(VideoModelExtractor):
    """X-CLIP video / text / video+text segment embeddings (module docstring)."""

    def __init__(self, model: str = DEFAULT_MODEL, modality: str = "video", revision: str | None = None,
                 device: str = "auto", batch_size: int = 16, precision: str = "fp32", num_workers: int = 0,
                 frames: int | None = None, text_conditioned_on_video: bool = False, video_source: str = "auto",
                 seek_gap_s: float = 1.0, worker_start: str = "forkserver") -> None:
        super().__init__(model, modality, device, batch_size, precision, num_workers, frames,
                         text_conditioned_on_video, video_source, seek_gap_s, worker_start)
        self.revision = revision

    def _load(self) -> None:
        from transformers import AutoImageProcessor, AutoTokenizer, XCLIPModel
        from transformers.utils import logging as hf_logging

        hf_logging.disable_progress_bar()
        src, kw = self.model_name, ({"revision": self.revision} if self.revision else {})
        try:
            model = XCLIPModel.from_pretrained(src, **kw)
        except (OSError, ValueError) as e:
            raise LatmosConfigError(f"xclip: cannot load model {src!r} ({first_line(e)})") from None
        cfg = model.config
        self.weights_sha256 = weights_sha256(model)
        self.num_frames_model = int(cfg.vision_config.num_frames)
        if self.frames is not None and self.frames != self.num_frames_model:
            raise LatmosConfigError(f"xclip: model {src!r} takes exactly {self.num_frames_model} frames per "
                                    f"video, not {self.frames}")
        self.num_frames = self.num_frames_model
        self.dim_single = int(cfg.projection_dim)
        self.max_length = int(cfg.text_config.max_position_embeddings)
        self.image_processor = self.tokenizer = None
        if self.needs_video or self.text_conditioned_on_video:
            try:
                self.image_processor = AutoImageProcessor.from_pretrained(src, **kw)
            except (OSError, ValueError) as e:
                raise LatmosConfigError(f"xclip: no image processor for {src!r} ({first_line(e)})") from None
            self.preprocess = _HFVideoPreprocess(self.image_processor)
        if self.modality != "video":
            try:
                self.tokenizer = AutoTokenizer.from_pretrained(src, **kw)
            except (OSError, ValueError) as e:
                raise LatmosConfigError(f"xclip: no tokenizer for {src!r} ({first_line(e)})") from None
            # transformers 5 offline can hand back a 2-token CLIPTokenizer instead of raising
            if len(self.tokenizer) < min(1000, int(cfg.text_config.vocab_size)):
                raise LatmosConfigError(f"xclip: tokenizer of {src!r} has only {len(self.tokenizer)} tokens "
                                        "(incomplete download or offline cache?)")
        self.model = model.to(device=self.device, dtype=self.torch_dtype).eval()

    def _model_provenance(self) -> dict[str, Any]:
        p = Path(self.model_name)
        ip = self.image_processor
        pre = None
        if ip is not None:
            d = ip.to_dict()
            pre = {k: d.get(k) for k in ("image_processor_type", "size", "crop_size", "resample", "do_center_crop",
                                         "rescale_factor", "image_mean", "image_std") if k in d}
        return {"model": p.name if p.is_dir() else self.model_name,
                "revision": self.revision or getattr(self.model.config, "_commit_hash", None),
                "weights_sha256": self.weights_sha256, "model_num_frames": self.num_frames_model,
                "preprocessing": pre,
                "tokenizer": None if self.tokenizer is None else {
                    "class": type(self.tokenizer).__name__, "max_length": self.max_length, "padding": "max_length"}}

    def _pixels(self, pixels: Any) -> Any:
        return pixels.to(device=self.device, dtype=self.torch_dtype, non_blocking=True)

    def _tokens(self, texts: list[str]) -> dict[str, Any]:
        enc = self.tokenizer(texts, padding="max_length", max_length=self.max_length, truncation=True,
                             return_tensors="pt")
        return {"input_ids": enc["input_ids"].to(self.device), "attention_mask": enc["attention_mask"].to(self.device)}

    def _encode_video(self, pixels: Any) -> np.ndarray:
        import torch

        with torch.inference_mode():
            return l2_normalise(_emb(self.model.get_video_features(pixel_values=self._pixels(pixels))))

    def _encode_text(self, texts: list[str]) -> np.ndarray:
        import torch

        with torch.inference_mode():
            return l2_normalise(_emb(self.model.get_text_features(**self._tokens(texts))))

    def _encode_text_on_video(self, texts: list[str], pixels: Any) -> np.ndarray:
        import torch

        with torch.inference_mode():
            out = self.model(**self._tokens(texts), pixel_values=self._pixels(pixels))
            t = out.text_embeds  # [B videos, B texts, D]: text j prompted by video i
            i = torch.arange(t.shape[0], device=t.device)
            return l2_normalise(t[i, i])
