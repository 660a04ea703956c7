"""The options of ``latmos extract`` (source, model, sharding and resume), shared with ``latmos run``,
and the call of :func:`feature_extractors.job.extract_features` from them."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from feature_extractors.job import ExtractSummary, extract_features
from pipeline.cli.common import add_out, add_progress, progress_enabled

__all__ = ["add_extract_arguments", "extract_kwargs", "run_extract_from_args"]


def add_extract_arguments(parser: argparse.ArgumentParser, common: bool = False) -> argparse.ArgumentParser:
    """Add the source options and the sharding/resume options of ``latmos extract`` to ``parser``.

    With ``common=True`` also ``--source``, ``--root``, ``--out``, ``--split`` and ``--no-progress``. Every option
    defaults to None/unset, so a source's own defaults apply; :func:`extract_kwargs` turns the parsed
    namespace into keyword arguments of :func:`extract_features`.
    """
    if common:
        parser.add_argument("--source", help="omnivore, egovlpv2, xclip or open_clip (key data.source)")
        parser.add_argument("--root", type=Path, help="Ego-Exo4D download root (key data.root)")
        add_out(parser, help="output directory of part files (or one .parquet file, unsharded)")
        add_progress(parser)
        parser.add_argument("--split", dest="splits", nargs="+", action="extend", default=None,
                            help="raw key-step splits to read (--split train val, or repeated; default train and val)")
    g = parser.add_argument_group("video-model sources (xclip, open_clip)")
    g.add_argument("--model", default=None,
                   help="xclip: Hub id or save_pretrained directory (default microsoft/xclip-base-patch32); "
                        "open_clip: architecture name, local directory or hf-hub:org/repo (default ViT-B-32)")
    g.add_argument("--modality", default=None, choices=["video", "text", "video+text"],
                   help="embedding modality (default video)")
    g.add_argument("--pretrained", default=None,
                   help="open_clip: pretrained tag or checkpoint file (default openai; 'none' = random weights)")
    g.add_argument("--revision", default=None, help="xclip: Hub revision (branch, tag or commit)")
    g.add_argument("--device", default=None, help="cpu, cuda, cuda:N (default: cuda if available)")
    g.add_argument("--batch-size", type=int, default=None, help="segments per model batch (default 16)")
    g.add_argument("--precision", default=None, choices=["fp32", "fp16", "bf16"], help="model precision")
    g.add_argument("--num-workers", type=int, default=None,
                   help="DataLoader worker processes decoding video (default 0 = in the main process)")
    g.add_argument("--frames", type=int, default=None,
                   help="frames per segment (open_clip, default 8; xclip: must equal the model's num_frames)")
    g.add_argument("--text-conditioned-on-video", action="store_true", default=False,
                   help="xclip: a text embedding prompted by the video, as the paper's original code made it "
                        "(leaks the label into the feature)")
    g.add_argument("--video-source", default=None, choices=["auto", "take", "clips"],
                   help="take videos (downscaled/448), benchmark clips (clips_448p), or auto (take, else clips)")
    s = parser.add_argument_group("sharding and resume")
    s.add_argument("--shard-index", type=int, default=0, help="this task's shard, 0-based (e.g. $SLURM_ARRAY_TASK_ID)")
    s.add_argument("--num-shards", type=int, default=1, help="number of shards")
    s.add_argument("--takes-per-part", type=int, default=16, help="takes per part file (the resume unit)")
    s.add_argument("--overwrite", action="store_true", default=False,
                   help="clear an output directory made with other settings")
    return parser


def extract_kwargs(args: argparse.Namespace) -> dict[str, Any]:
    """Keyword arguments of :func:`extract_features` from a namespace parsed with :func:`add_extract_arguments`
    (``source``/``root``/``out``/``splits`` included when present)."""
    keys = ["model", "modality", "pretrained", "revision", "device", "batch_size", "precision", "num_workers",
            "frames", "text_conditioned_on_video", "video_source", "shard_index", "num_shards", "takes_per_part",
            "overwrite"]
    kw = {k: getattr(args, k) for k in keys if hasattr(args, k)}
    for k in ("source", "root", "out"):
        if getattr(args, k, None) is not None:
            kw[k] = getattr(args, k)
    if getattr(args, "splits", None):
        kw["splits"] = tuple(args.splits)
    return kw


def run_extract_from_args(args: argparse.Namespace) -> ExtractSummary:
    """Run :func:`extract_features` from a ``latmos extract`` namespace (``--source``, ``--root``,
    ``--out``, ``--split`` (``dest="splits"``), ``--no-progress`` and the options of
    :func:`add_extract_arguments`); prints :meth:`ExtractSummary.report` to stderr and returns the summary."""
    kw = extract_kwargs(args)
    splits = kw.pop("splits", None) or ("train", "val")
    summary = extract_features(kw.pop("source"), kw.pop("root"), kw.pop("out"), tuple(splits),
                               progress=progress_enabled(args), **kw)
    print(summary.report(), file=sys.stderr)
    return summary
