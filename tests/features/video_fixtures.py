"""Test helpers: tiny mp4 files in the real Ego-Exo4D layouts, annotation roots and tiny random models.

* :func:`write_video` encodes a small H.264 mp4 whose frame ``i`` shows ``i`` in binary (vertical
  bands), so :func:`frame_index` can tell which frame a decoder returned.
* :func:`take_video_path` — ``takes/<take_name>/frame_aligned_videos/downscaled/448/aria01_214-1.mp4``;
  :func:`clip_path` — ``keystep_benchmark/clips_448p/<split>/<take_name>/start<s>_end<e>_aria02_214-1.mp4``.
* :func:`write_root` writes ``takes.json`` and ``annotations/keystep_{train,val}.json``.
* :func:`tiny_xclip_dir` / :func:`tiny_openclip_dir` save randomly initialised models that load by
  path through the real loading code (no download).
"""

from __future__ import annotations

import gzip
import importlib.resources
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

BITS = 10
BAND = 6
WIDTH, HEIGHT = 64, 48


def frame_image(i: int, tint: int = 0, width: int = WIDTH, height: int = HEIGHT) -> np.ndarray:
    img = np.full((height, width, 3), 40, np.uint8)
    img[:, :, 2] = tint % 256
    for b in range(BITS):
        if (i >> b) & 1:
            img[:, b * BAND:(b + 1) * BAND, :2] = 230
    img[:, BITS * BAND:, 1] = (i * 37) % 256  # some texture that varies per frame
    return img


def frame_index(img: np.ndarray) -> int:
    """The frame number encoded by :func:`frame_image` (robust to compression)."""
    return sum(1 << b for b in range(BITS) if img[:, b * BAND + 1:(b + 1) * BAND - 1, 0].mean() > 135)


def write_video(path: Path, num_frames: int, fps: int = 10, gop: int = 5, tint: int = 0,
                size: tuple[int, int] | None = None) -> Path:
    """Encode ``num_frames`` index-coded frames as H.264 ``path`` (closed GOPs of ``gop`` frames)."""
    import av

    path.parent.mkdir(parents=True, exist_ok=True)
    w, h = size or (WIDTH, HEIGHT)
    with av.open(str(path), "w") as c:
        s = c.add_stream("libx264", rate=fps)
        s.width, s.height, s.pix_fmt = w, h, "yuv420p"
        s.codec_context.gop_size = gop
        s.options = {"preset": "ultrafast", "crf": "12", "bframes": "2", "keyint_min": str(gop),
                     "sc_threshold": "0", "threads": "1"}
        for i in range(num_frames):
            img = frame_image(i, tint, w, h)
            for p in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    return path


def take_video_path(root: Path, take_name: str, cam: str = "aria01") -> Path:
    return root / "takes" / take_name / "frame_aligned_videos" / "downscaled" / "448" / f"{cam}_214-1.mp4"


def clip_path(root: Path, split: str, take_name: str, start: float, end: float, cam: str = "aria02_214-1") -> Path:
    return root / "keystep_benchmark" / "clips_448p" / split / take_name / f"start{start}_end{end}_{cam}.mp4"


@dataclass
class TakeSpec:
    uid: str
    name: str
    split: str
    segments: list[tuple[float, float]]
    video_frames: int | None = None  # None: no take video
    fps: int = 10
    corrupt: bool = False
    clips: bool = False  # benchmark clips instead of a take video
    no_description: bool = False
    tint: int = 0
    extra: dict = field(default_factory=dict)


def write_root(root: Path, specs: list[TakeSpec]) -> Path:
    """Annotations + videos for ``specs`` under ``root``."""
    root.mkdir(parents=True, exist_ok=True)
    takes_json = []
    per_split: dict[str, dict] = {"train": {}, "val": {}}
    for k, t in enumerate(specs):
        segs = []
        for j, (s, e) in enumerate(t.segments):
            seg = {"start_time": s, "end_time": e, "step_id": j, "step_unique_id": 100 + (k + j) % 5,
                   "step_name": f"step {(k + j) % 5}", "is_essential": True}
            if not t.no_description:
                seg["step_description"] = f"do the thing number {(k + j) % 5} with care"
            segs.append(seg)
        per_split[t.split][t.uid] = {"take_uid": t.uid, "take_name": t.name, "scenario": "Cooking",
                                     "segments": segs}
        dur = (t.video_frames or 0) / t.fps if t.video_frames else max(e for _, e in t.segments)
        takes_json.append({"take_uid": t.uid, "take_name": t.name, "duration_sec": dur,
                           "root_dir": f"takes/{t.name}"})
        if t.corrupt:
            p = take_video_path(root, t.name)
            p.parent.mkdir(parents=True, exist_ok=True)
            p.write_bytes(b"\x00\x00\x00\x18ftypmp42" + bytes(range(256)) * 20)
        elif t.clips and t.video_frames:
            for s, e in t.segments:
                n = max(1, int(round((e - s) * t.fps)))
                write_video(clip_path(root, t.split, t.name, s, e), n, t.fps, tint=t.tint)
        elif t.video_frames:
            write_video(take_video_path(root, t.name), t.video_frames, t.fps, tint=t.tint)
    ann = root / "annotations"
    ann.mkdir(exist_ok=True)
    for split, takes in per_split.items():
        (ann / f"keystep_{split}.json").write_text(json.dumps({"annotations": takes, "taxonomy": {},
                                                                "vocabulary": {}}))
    (root / "takes.json").write_text(json.dumps(takes_json))
    return root


def _bytes_to_unicode() -> dict[int, str]:
    bs = list(range(ord("!"), ord("~") + 1)) + list(range(ord("¡"), ord("¬") + 1)) + list(range(ord("®"), ord("ÿ") + 1))
    cs, n = bs[:], 0
    for b in range(256):
        if b not in bs:
            bs.append(b)
            cs.append(256 + n)
            n += 1
    return dict(zip(bs, map(chr, cs)))


def clip_tokenizer():
    """A real 49408-token CLIP tokenizer built offline from open_clip's bundled BPE file."""
    from transformers import CLIPTokenizer

    bpe = importlib.resources.files("open_clip") / "bpe_simple_vocab_16e6.txt.gz"
    lines = gzip.open(bpe).read().decode("utf-8").split("\n")
    merges = [tuple(m.split()) for m in lines[1:49152 - 256 - 2 + 1]]
    vocab = list(_bytes_to_unicode().values())
    vocab = vocab + [v + "</w>" for v in vocab] + ["".join(m) for m in merges] + ["<|startoftext|>", "<|endoftext|>"]
    tok = CLIPTokenizer(vocab={v: i for i, v in enumerate(vocab)}, merges=merges)  # NOT vocab_file=
    assert tok.vocab_size == 49408
    return tok


def tiny_xclip_dir(path: Path, num_frames: int = 4, with_text: bool = True, seed: int = 0) -> Path:
    """Save a randomly initialised tiny XCLIP (model + processor) to ``path``; projection_dim 16."""
    import torch
    from transformers import VideoMAEImageProcessor, XCLIPConfig, XCLIPModel, XCLIPProcessor

    cfg = XCLIPConfig(
        text_config=dict(vocab_size=49408, hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                         num_attention_heads=4, max_position_embeddings=77),
        vision_config=dict(hidden_size=32, intermediate_size=64, num_hidden_layers=1, num_attention_heads=4,
                           image_size=32, patch_size=16, num_frames=num_frames, mit_hidden_size=16,
                           mit_intermediate_size=32, mit_num_hidden_layers=1, mit_num_attention_heads=2),
        projection_dim=16, prompt_layers=1, prompt_num_attention_heads=2)
    torch.manual_seed(seed)
    model = XCLIPModel(cfg).eval()
    model.save_pretrained(path)
    ip = VideoMAEImageProcessor(size={"shortest_edge": 32}, crop_size={"height": 32, "width": 32},
                                image_mean=[0.485, 0.456, 0.406], image_std=[0.229, 0.224, 0.225])
    if with_text:
        XCLIPProcessor(image_processor=ip, tokenizer=clip_tokenizer()).save_pretrained(path)
    else:
        ip.save_pretrained(path)
    return path


def tiny_openclip_dir(path: Path, seed: int = 0) -> Path:
    """Save a randomly initialised tiny open_clip CLIP as ``open_clip_config.json`` +
    ``open_clip_model.safetensors`` (open_clip's ``local-dir:`` layout); embed_dim 16."""
    import open_clip
    import torch
    from safetensors.torch import save_file

    model_cfg = {"embed_dim": 16,
                 "vision_cfg": {"image_size": 32, "layers": 1, "width": 32, "head_width": 16, "patch_size": 16},
                 "text_cfg": {"context_length": 77, "vocab_size": 49408, "width": 32, "heads": 2, "layers": 1}}
    torch.manual_seed(seed)
    model = open_clip.CLIP(**model_cfg)
    path.mkdir(parents=True, exist_ok=True)
    (path / "open_clip_config.json").write_text(json.dumps({
        "model_cfg": model_cfg,
        "preprocess_cfg": {"size": 32, "mean": [0.48145466, 0.4578275, 0.40821073],
                           "std": [0.26862954, 0.26130258, 0.27577711], "interpolation": "bicubic",
                           "resize_mode": "shortest"}}))
    save_file({k: v.contiguous() for k, v in model.state_dict().items()}, str(path / "open_clip_model.safetensors"))
    return path


def read_frames_full_for_test(path: Path, indices) -> np.ndarray:
    """Frames ``indices`` by decoding the whole file sequentially (independent of the seeking reader)."""
    import av

    want = [int(i) for i in indices]
    got = {}
    with av.open(str(path)) as c:
        for i, f in enumerate(c.decode(video=0)):
            if i in want:
                got[i] = f.to_ndarray(format="rgb24", threads=1)
    return np.stack([got[i] for i in want])
