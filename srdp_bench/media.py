"""``python -m srdp_bench.media``: the README's looping GIF of one expert episode per task.

    python -m srdp_bench.media                                  # both tasks -> docs/figures/<task>_episode.gif
    python -m srdp_bench.media --task coating --seed 5001
    python -m srdp_bench.media --task coating --from-video runs/v/videos/g0-t0-seed20001.mp4

Per task it runs the scripted expert for one episode through the harness with ``--video 1``
(``python -m srdp_bench.eval --policy expert --task T --seeds SEED --video 1``: the ``paper``
protocol's step limit, CPU rendering, the info overlay), then turns that MP4 into a GIF: ``frames``
frames evenly spaced over the episode, ``width`` pixels wide, looping, under ``max_mb`` (the width
and then the frame count shrink until it fits). ``--from-video`` converts a given MP4 instead of
running the expert. The GIF is written atomically; the episode's run folder (rows and MP4) is
kept under ``--keep DIR`` if given, else deleted. Needs a Vulkan device (as ``--video`` does)
unless ``--from-video``. Exit status 2 with one line for bad input.
"""

from __future__ import annotations

import io
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import tyro


@dataclass
class MediaConfig:
    """Make docs/figures/<task>_episode.gif: one expert episode per task as a short looping GIF."""

    task: str = "all"
    """task name (coating, inner) or all"""
    seed: int = 5001
    """episode seed (5001: the first of the illustration seeds 5001-5024; not a protocol seed)"""
    out: Path = Path("docs/figures")
    """folder for <task>_episode.gif"""
    from_video: Optional[Path] = None
    """convert this MP4 instead of running the expert (one task only)"""
    keep: Optional[Path] = None
    """keep the expert's run folder (rows, run.json, videos/) under DIR/<task>/ (default: deleted)"""
    frames: int = 60
    """frames in the GIF (evenly spaced over the episode)"""
    width: int = 384
    """GIF width in pixels (the render camera is 512 x 512)"""
    frame_ms: int = 100
    """display time of each GIF frame"""
    max_mb: float = 2.0
    """size limit of each GIF"""


class MediaError(Exception):
    """Bad input: ``error: ...``, exit status 2."""


def read_frames(video: Path) -> list[np.ndarray]:
    import imageio

    reader = imageio.get_reader(str(video))
    try:
        return [np.asarray(f) for f in reader]
    finally:
        reader.close()


def pick(frames: list, n: int) -> list:
    """``n`` frames evenly spaced from the first to the last (all of them if there are fewer)."""
    if len(frames) <= n:
        return list(frames)
    idx = np.linspace(0, len(frames) - 1, n).round().astype(int)
    return [frames[i] for i in idx]


def gif_bytes(frames: list[np.ndarray], width: int, frame_ms: int) -> bytes:
    """A looping GIF of ``frames`` scaled to ``width`` pixels (one adaptive palette per frame)."""
    from PIL import Image

    imgs = []
    for f in frames:
        im = Image.fromarray(f)
        h = max(1, round(im.height * width / im.width))
        imgs.append(im.resize((width, h), Image.LANCZOS).convert("P", palette=Image.ADAPTIVE, colors=128))
    buf = io.BytesIO()
    imgs[0].save(buf, format="GIF", save_all=True, append_images=imgs[1:], duration=frame_ms, loop=0,
                 optimize=True, disposal=1)
    return buf.getvalue()


def fit_gif(frames: list[np.ndarray], *, n: int, width: int, frame_ms: int, max_bytes: int) -> tuple[bytes, int, int]:
    """(GIF bytes, frames, width) of the largest GIF under ``max_bytes``: narrower first, then fewer frames."""
    while True:
        chosen = pick(frames, n)
        data = gif_bytes(chosen, width, frame_ms)
        if len(data) <= max_bytes:
            return data, len(chosen), width
        if width > 256:
            width = max(256, int(width * 0.85))
        elif n > 12:
            n = max(12, int(n * 0.75))
        else:
            raise MediaError(f"cannot fit the GIF in {max_bytes / 1e6:.1f} MB ({len(data) / 1e6:.1f} MB at "
                             f"{n} frames, {width} px)")


def expert_video(task: str, seed: int, run_dir: Path) -> Path:
    """Run the expert for one episode with ``--video 1`` into ``run_dir``; the MP4's path."""
    from srdp_bench.eval import main as eval_main

    rc = eval_main(["--policy", "expert", "--task", task, "--seeds", str(seed), "--video", "1", "--out",
                    str(run_dir), "--no-progress", "--no-plots"])
    if rc != 0:
        raise MediaError(f"the expert run for {task} failed (exit status {rc}; see above)")
    vids = sorted((run_dir / "videos").glob("*.mp4"))
    if not vids:
        raise MediaError(f"the expert run for {task} wrote no video in {run_dir / 'videos'}")
    return vids[0]


def make_gif(cfg: MediaConfig, task: str, video: Path) -> Path:
    from srdp_bench.atomic_io import atomic_write_bytes

    frames = read_frames(video)
    if not frames:
        raise MediaError(f"{video}: no frames")
    data, n, width = fit_gif(frames, n=cfg.frames, width=cfg.width, frame_ms=cfg.frame_ms,
                             max_bytes=int(cfg.max_mb * 1e6))
    path = cfg.out / f"{task}_episode.gif"
    atomic_write_bytes(path, data)
    print(f"wrote {path}: {n} of {len(frames)} frames, {width} px, {len(data) / 1e6:.2f} MB", flush=True)
    return path


def run(cfg: MediaConfig) -> int:
    from srdp_bench.evaluation.runner import task_env_ids

    ids = task_env_ids()
    tasks = list(ids) if cfg.task == "all" else [cfg.task]
    for t in tasks:
        if t not in ids:
            raise MediaError(f"unknown task {cfg.task!r}; valid: {', '.join([*ids, 'all'])}")
    if cfg.frames < 2 or cfg.width < 16 or cfg.frame_ms < 10 or cfg.max_mb <= 0:
        raise MediaError("--frames must be >= 2, --width >= 16, --frame-ms >= 10 and --max-mb > 0")
    if cfg.from_video is not None:
        if len(tasks) != 1:
            raise MediaError("--from-video converts one MP4: give its --task")
        if not cfg.from_video.is_file():
            raise MediaError(f"--from-video {cfg.from_video}: no such file")
        make_gif(cfg, tasks[0], cfg.from_video)
        return 0
    from srdp_bench.evaluation.video import render_device_message

    why = render_device_message(instead="or convert an existing MP4 with --from-video")
    if why:
        raise MediaError(why)
    for t in tasks:
        if cfg.keep is not None:
            make_gif(cfg, t, expert_video(t, cfg.seed, cfg.keep / t))
            continue
        with tempfile.TemporaryDirectory(prefix=f"srdp-media-{t}-") as tmp:
            make_gif(cfg, t, expert_video(t, cfg.seed, Path(tmp) / t))
    return 0


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    try:
        return run(tyro.cli(MediaConfig, args=argv, prog="python -m srdp_bench.media"))
    except MediaError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
