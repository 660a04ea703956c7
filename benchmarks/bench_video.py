"""Benchmark of the video feature extraction (``python benchmarks/bench_video.py``).

Three measurements, printed as a table and written as JSON (``--json``):

1. **seek vs full decode** (and the decode cost per segment of consecutive 3/10/30 s segments) — on one synthetic 448x448 30 fps H.264 take of ``--minutes`` minutes
   (per GOP length in ``--gops``), the time to get 8 frames spread uniformly over the take with
   :class:`feature_extractors.video.VideoReader` (seeking) and by decoding the whole video
   (:func:`feature_extractors.video.read_frames_full`, every frame converted to RGB as the
   reference's ``read_video`` did); wanted frames per second of each and the speed-up.
2. **end-to-end segments/s on CPU** — :func:`feature_extractors.job.extract_features` with a tiny
   random XCLIP over a synthetic root (``--takes`` takes of 60 s at 64x48 px, a segment every 5 s),
   for ``num_workers`` 0 and 2, after a warm-up run (imports and worker start-up excluded; the
   timed run includes model loading, worker start, decoding, the model and writing the parts).
3. **peak RSS vs video length** — a fresh process per length reads 8 frames per 10 s segment over
   the whole take with the seeking reader; its peak RSS (``VmHWM``, reset after the imports; Linux)
   should not grow with the length. One reference process decodes a 1-minute take fully into memory for comparison.

4. optional ``--full-size DEVICE``: model-only segments/s of a full-size randomly initialised
   XCLIP (the ``xclip-base-patch32`` shape, 8 frames of 224 px) in fp32 and bf16 — the GPU check
   (``--full-size cuda``).

Everything runs offline; videos are encoded by the script (cached in ``--work``).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

os.environ.setdefault("HF_HUB_OFFLINE", "1")
HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent / "tests" / "features"))  # video_fixtures: tiny models, roots


def encode_take(path: Path, seconds: float, gop: int, fps: int = 30, size: int = 448) -> Path:
    """A synthetic take: a textured image drifting across the frame plus the frame number in bands."""
    import av

    if path.exists():
        return path
    path.parent.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(0)
    base = rng.integers(0, 255, (size, size * 2, 3), dtype=np.uint8)
    base = (base.astype(np.uint16) + np.roll(base, 1, axis=0) + np.roll(base, 1, axis=1)) // 3  # smoother texture
    base = base.astype(np.uint8)
    tmp = path.with_suffix(".tmp.mp4")
    with av.open(str(tmp), "w") as c:
        s = c.add_stream("libx264", rate=fps)
        s.width = s.height = size
        s.pix_fmt = "yuv420p"
        s.codec_context.gop_size = gop
        s.options = {"preset": "ultrafast", "crf": "23", "keyint_min": str(gop), "sc_threshold": "0"}
        for i in range(int(seconds * fps)):
            x = (i * 2) % size
            img = np.ascontiguousarray(base[:, x:x + size])
            for b in range(14):
                if (i >> b) & 1:
                    img[:16, b * 16:(b + 1) * 16] = 255
            for p in s.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                c.mux(p)
        for p in s.encode():
            c.mux(p)
    tmp.replace(path)
    return path


def bench_seek_vs_full(work: Path, minutes: float, gops: list[int], n_frames: int = 8) -> list[dict]:
    from feature_extractors.video import VideoReader, read_frames_full, sample_frame_indices

    rows = []
    for gop in gops:
        path = encode_take(work / f"take_{minutes:g}min_gop{gop}.mp4", minutes * 60, gop)
        with VideoReader(path) as r:
            info = r.info
        idx = sample_frame_indices(0, info.duration, n_frames, info.fps, info.num_frames)
        best_seek, decoded = float("inf"), 0
        for _ in range(3):
            t0 = time.perf_counter()
            with VideoReader(path) as r:
                a = r.read(idx)
                decoded = r.frames_decoded
            best_seek = min(best_seek, time.perf_counter() - t0)
        t0 = time.perf_counter()
        b = read_frames_full(path, idx, convert_threads=1)
        full = time.perf_counter() - t0
        assert np.array_equal(a, b), "seeking and full decoding disagree"
        rows.append({"video": f"{minutes:g} min, 448x448 30 fps, GOP {gop}", "frames": info.num_frames,
                     "wanted": n_frames, "seek_s": round(best_seek, 3), "seek_frames_decoded": decoded,
                     "full_s": round(full, 2), "seek_fps": round(n_frames / best_seek, 1),
                     "full_fps": round(n_frames / full, 2), "speedup": round(full / best_seek, 1)})
    return rows


def bench_segments(work: Path, minutes: float, gops: list[int], seg_lens=(3.0, 10.0, 30.0)) -> list[dict]:
    """Decode cost per segment (8 frames, one reader over consecutive segments, one thread)."""
    from feature_extractors.video import VideoReader, sample_frame_indices

    rows = []
    for gop in gops:
        path = encode_take(work / f"take_{minutes:g}min_gop{gop}.mp4", minutes * 60, gop)
        for seg in seg_lens:
            with VideoReader(path, threads=1) as r:
                info = r.info
                starts = np.arange(0, min(info.duration, 120.0) - seg + 1e-9, seg)
                t0 = time.perf_counter()
                for st in starts:
                    r.read(sample_frame_indices(st, st + seg, 8, info.fps, info.num_frames))
                dt = time.perf_counter() - t0
                rows.append({"gop": gop, "segment_s": seg, "ms_per_segment": round(1000 * dt / len(starts), 1),
                             "frames_decoded_per_segment": round(r.frames_decoded / len(starts)),
                             "segments_per_s_one_core": round(len(starts) / dt, 1)})
    return rows


def bench_end_to_end(work: Path, takes: int, workers: list[int]) -> list[dict]:
    import video_fixtures as vf
    from video_fixtures import TakeSpec

    from feature_extractors.job import extract_features

    root = work / f"root_{takes}"
    if not (root / "takes.json").exists():
        specs = [TakeSpec(f"uid-{i:03d}", f"take_{i:03d}", "train" if i % 4 else "val",
                          [(s, s + 5.0) for s in np.arange(0, 60, 5.0)], video_frames=60 * 10, fps=10, tint=i * 7)
                 for i in range(takes)]
        vf.write_root(root, specs)
    model = work / "tiny-xclip-8"
    if not model.exists():
        vf.tiny_xclip_dir(model, num_frames=8)
    from transformers import AutoImageProcessor, XCLIPModel  # noqa: F401  (import cost is not throughput)

    rows = []
    for w in workers:
        # warm-up on 2 takes: imports, the workers' forkserver, oneDNN kernels
        extract_features("xclip", root, Path(tempfile.mkdtemp(dir=work)) / "warm", ("val",), progress=False,
                         model=str(model), device="cpu", batch_size=16, num_workers=w, takes_per_part=8)
        out = Path(tempfile.mkdtemp(dir=work)) / "feats"
        t0 = time.perf_counter()
        s = extract_features("xclip", root, out, progress=False, model=str(model), device="cpu", batch_size=16,
                             num_workers=w, takes_per_part=8)
        dt = time.perf_counter() - t0
        rows.append({"num_workers": w, "takes": s.num_takes, "segments": s.num_segments, "seconds": round(dt, 2),
                     "segments_per_s": round(s.num_segments / dt, 1)})
    return rows


def bench_full_size(device: str, batch: int, iters: int, config=None) -> list[dict]:
    """Model throughput of a full-size (xclip-base-patch32 shape) randomly initialised XCLIP, fp32 vs bf16
    (``config``: another ``XCLIPConfig``, e.g. a tiny one for a smoke run)."""
    import torch
    from transformers import XCLIPConfig, XCLIPModel

    torch.manual_seed(0)
    config = config or XCLIPConfig()
    model = XCLIPModel(config).eval()
    size, frames = config.vision_config.image_size, config.vision_config.num_frames
    rows = []
    for prec, dtype in (("fp32", torch.float32), ("bf16", torch.bfloat16)):
        m = model.to(device=device, dtype=dtype)
        x = torch.randn(batch, frames, 3, size, size, device=device, dtype=dtype)
        with torch.inference_mode():
            m.get_video_features(pixel_values=x)  # warm-up
            if device.startswith("cuda"):
                torch.cuda.synchronize()
            t0 = time.perf_counter()
            for _ in range(iters):
                m.get_video_features(pixel_values=x)
            if device.startswith("cuda"):
                torch.cuda.synchronize()
            dt = time.perf_counter() - t0
        rows.append({"device": device, "precision": prec, "batch": batch,
                     "segments_per_s": round(batch * iters / dt, 1)})
    return rows


_RSS_CHILD = r"""
import sys, numpy as np
sys.path.insert(0, {src!r})
from feature_extractors.video import VideoReader, read_frames_full, sample_frame_indices
import av  # noqa: F401  (imports before the baseline)

def status(key):
    for line in open("/proc/self/status"):
        if line.startswith(key):
            return int(line.split()[1])  # kB

path, mode = sys.argv[1], sys.argv[2]
open("/proc/self/clear_refs", "w").write("5")  # reset the high-water mark (ru_maxrss is inherited over exec)
base = status("VmRSS:")
if mode == "seek":
    with VideoReader(path) as r:
        info = r.info
        n = 0
        for s in np.arange(0, info.duration, 10.0):
            n += len(r.read(sample_frame_indices(s, s + 10.0, 8, info.fps, info.num_frames)))
else:
    n = len(read_frames_full(path, None, keep_all=True))
print(status("VmHWM:"), base, n)
"""


def bench_rss(work: Path, minutes_list: list[float], gop: int) -> list[dict]:
    code = _RSS_CHILD.format(src=str(HERE.parent))
    rows = []
    for minutes in minutes_list:
        path = encode_take(work / f"take_{minutes:g}min_gop{gop}.mp4", minutes * 60, gop)
        modes = ["seek"] + (["full (reference: all frames in memory)"] if minutes == min(minutes_list) else [])
        for mode in modes:
            out = subprocess.run([sys.executable, "-c", code, str(path), mode.split()[0]], capture_output=True,
                                 text=True, check=True).stdout.split()
            peak, base, n = int(out[0]), int(out[1]), int(out[2])
            rows.append({"video_min": minutes, "mode": mode, "frames_returned": n,
                         "peak_rss_mib": round(peak / 1024, 1), "after_imports_mib": round(base / 1024, 1),
                         "growth_mib": round((peak - base) / 1024, 1)})
    return rows


def _table(rows: list[dict]) -> str:
    if not rows:
        return ""
    keys = list(rows[0])
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    lines += ["| " + " | ".join(str(r[k]) for k in keys) + " |" for r in rows]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "latmos_bench_video")
    ap.add_argument("--minutes", type=float, default=5.0, help="length of the seek-vs-full take")
    ap.add_argument("--gops", default="30,250", help="GOP lengths (frames) to encode the take with")
    ap.add_argument("--takes", type=int, default=32, help="takes of the end-to-end run (12 segments each)")
    ap.add_argument("--workers", default="0,2", help="num_workers values of the end-to-end run")
    ap.add_argument("--rss-minutes", default="1,2,5", help="video lengths of the RSS measurement")
    ap.add_argument("--full-size", default=None, metavar="DEVICE",
                    help="also time a full-size random XCLIP (fp32 vs bf16) on DEVICE, e.g. cuda")
    ap.add_argument("--full-size-batch", type=int, default=32)
    ap.add_argument("--skip", default="", help="comma list of parts to skip: seek,e2e,rss")
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    a.work.mkdir(parents=True, exist_ok=True)
    skip = set(filter(None, a.skip.split(",")))
    res: dict[str, list[dict]] = {}
    if "seek" not in skip:
        res["seek_vs_full"] = bench_seek_vs_full(a.work, a.minutes, [int(g) for g in a.gops.split(",")])
        print("## seek vs full decode (8 frames spread over the take)\n" + _table(res["seek_vs_full"]), flush=True)
        res["per_segment"] = bench_segments(a.work, a.minutes, [int(g) for g in a.gops.split(",")])
        print("\n## decode cost per segment (8 frames, consecutive segments, 1 thread)\n"
              + _table(res["per_segment"]), flush=True)
    if "e2e" not in skip:
        res["end_to_end"] = bench_end_to_end(a.work, a.takes, [int(w) for w in a.workers.split(",")])
        print("\n## end-to-end, tiny XCLIP (8 frames, 32 px), CPU\n" + _table(res["end_to_end"]), flush=True)
    if "rss" not in skip:
        res["rss"] = bench_rss(a.work, [float(m) for m in a.rss_minutes.split(",")], 250)
        print("\n## peak RSS vs video length (8 frames per 10 s segment over the whole take)\n"
              + _table(res["rss"]), flush=True)
    if a.full_size:
        res["full_size"] = bench_full_size(a.full_size, a.full_size_batch, 3 if a.full_size == "cpu" else 20)
        print("\n## full-size XCLIP (base-patch32 shape, random weights), model only\n"
              + _table(res["full_size"]), flush=True)
    res["machine"] = [{"cpus": os.cpu_count(), "python": sys.version.split()[0],
                       "ru_maxrss_self_mib": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)}]
    if a.json:
        a.json.write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
