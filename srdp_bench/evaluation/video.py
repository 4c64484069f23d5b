"""Episode videos for the harness (``python -m srdp_bench.eval ... --video N``).

* :func:`render_device_message` — why videos cannot be made here (no Vulkan device), or None.
* :func:`make_recording_env` — the task env with the harness settings plus a render camera:
  ``gym.make(env_id, obs_mode="state", sim_backend="physx_cpu", render_backend="cpu",
  render_mode="rgb_array")``. The physics, the observations and ``info`` are those of
  :func:`srdp_bench.evaluation.runner.make_task_env`; rendering only reads the scene, so an
  episode gives the same row in either env (wall time aside; ``tests/test_video.py`` checks it).
* :func:`episodes_to_record` — which of the episodes a process runs get a video: those among
  the first N of the run's plan (protocol order), so shards (``--shard``/``--workers``) record
  between them the same episodes one process would.
* :class:`EpisodeRecorder` — ManiSkill's ``RecordEpisode`` wrapper (``save_trajectory=False``,
  ``info_on_video=True``) around that env: it records the episodes it is told to, streams the
  frames to an MP4 under a temporary name while the episode runs, and publishes it as
  ``<group>-<trial>-<seed>.mp4`` (``g0-t1-seed20002.mp4``) when the next episode starts or
  :meth:`EpisodeRecorder.finish` is called; :meth:`EpisodeRecorder.discard` drops an unfinished
  one (Ctrl-C). A file of that name is never replaced: the video then takes the next free name
  (``g0-t1-seed20002.2.mp4``) and a note says so.

The overlay (top left, every frame after the first) shows the step's ``info`` as ManiSkill's
``put_info_on_image`` draws it, cut down to what a viewer needs (:data:`OVERLAY`): simulated time,
the current stage (index and name), the measured polishing force, the achieved feed, the spindle
speed and the support force of the stabilising arm.
"""

from __future__ import annotations

import itertools
import os
import sys
from pathlib import Path
from typing import Callable, Iterable

import gymnasium as gym
import numpy as np
from mani_skill.utils.wrappers.record import RecordEpisode

VIDEO_DIR = "videos"
RENDER_KW = dict(render_backend="cpu", render_mode="rgb_array")
#: info key -> (label, scale, format) of the overlay lines after time and stage
OVERLAY = (("force", "force", 1.0, "{:.1f} N"),
           ("feed", "feed", 1000.0, "{:.1f} mm/s"),
           ("spindle_rpm", "spindle", 1.0, "{:.0f} rpm"),
           ("support_force", "support force", 1.0, "{:.1f} N"))


def render_device_message(instead: str = "run without --video") -> str | None:
    """None where SAPIEN can render (a Vulkan device exists), else the one-line reason, ending with
    what to do ``instead``."""
    from srdp_bench.tasks.robots import render_device_available

    if render_device_available():
        return None
    return ("--video needs a Vulkan render device and SAPIEN found none (on a machine without a GPU, "
            f"scripts/install-vulkan.sh installs Mesa lavapipe, a CPU one); {instead}")


def make_recording_env(task: str, *, max_episode_steps: int | None = None, camera_size: int | None = None):
    """The task env of :func:`~srdp_bench.evaluation.runner.make_task_env` with CPU rendering and
    ``render_mode="rgb_array"`` (the env's 512 x 512 render camera, or ``camera_size`` square)."""
    import gymnasium as gym

    from .runner import ENV_KW, UnknownTaskError, task_env_ids

    ids = task_env_ids()
    if task not in ids:
        raise UnknownTaskError(f"unknown task {task!r}; valid: {', '.join(ids)}")
    kw = dict(ENV_KW, **RENDER_KW)
    if max_episode_steps:
        kw["max_episode_steps"] = int(max_episode_steps)
    if camera_size:
        kw["human_render_camera_configs"] = dict(width=int(camera_size), height=int(camera_size))
    return gym.make(ids[task], **kw)


def episodes_to_record(plan: list, todo: Iterable, n: int) -> list:
    """The episodes of ``todo`` (what this process runs, in run order) among the first ``n`` of ``plan``."""
    first = {e.key() for e in plan[:max(int(n), 0)]}
    return [e for e in todo if e.key() in first]


def video_name(episode) -> str:
    return f"g{episode.group}-t{episode.trial}-seed{episode.seed}.mp4"


def publish(tmp: Path, final: Path) -> Path:
    """Give the finished file ``tmp`` the name ``final``, or ``<stem>.2<suffix>``, ``.3``, ... when
    that name is taken (hard link then unlink: an existing file is never replaced, even by a
    concurrent writer). Returns the name used."""
    tmp, final = Path(tmp), Path(final)
    for i in itertools.count(1):
        cand = final if i == 1 else final.with_name(f"{final.stem}.{i}{final.suffix}")
        try:
            os.link(tmp, cand)
        except FileExistsError:
            continue
        except OSError:              # a file system without hard links
            if cand.exists():
                continue
            os.replace(tmp, cand)
            return cand
        os.unlink(tmp)
        return cand
    raise AssertionError("unreachable")


def overlay_lines(info: dict, stage_names: tuple[str, ...], t: float | None = None) -> dict[str, str]:
    """The overlay of one frame: ``{label: text}`` from the step's ``info`` (its per-env scalars
    ``stage``, ``force``, ``feed``, ``spindle_rpm``, ``support_force``, first env), in display units."""
    def val(key):
        v = info.get(key)
        if v is None:
            return None
        if hasattr(v, "detach"):
            v = v.detach().cpu().numpy()
        v = np.asarray(v, dtype=np.float64).reshape(-1)
        return float(v[0]) if v.size else None

    out: dict[str, str] = {}
    if t is not None:
        out["t"] = f"{t:.2f} s"
    s = val("stage")
    if s is not None:
        s = int(round(s))
        out["stage"] = (f"{s + 1}/{len(stage_names)} {stage_names[s]}" if 0 <= s < len(stage_names)
                        else "workflow done")
    for key, label, scale, fmt in OVERLAY:
        v = val(key)
        if v is not None:
            out[label] = fmt.format(v * scale)
    return out


class EpisodeRecorder(RecordEpisode):
    """``RecordEpisode`` (no trajectory, info on video) that writes one MP4 per chosen episode.

    ``episodes``: the episodes to record, in the order they will run (each is recognised by the
    seed of the ``reset`` that starts it; the harness runs them in this order). ``frame_every``:
    keep one frame in k (1: every control step; the video then plays in real time at the env's
    control frequency, unless ``fps`` is given). ``on_saved(path, frames)`` is called for each
    video published.
    """

    def __init__(self, env, out_dir: Path | str, episodes: Iterable = (), *, fps: int | None = None,
                 frame_every: int = 1, quality: float = 5, on_saved: Callable[[Path, int], None] | None = None):
        self._writer = None
        u = env.unwrapped
        self.dt = 1.0 / float(u.control_freq)
        self.frame_every = max(int(frame_every), 1)
        super().__init__(env, str(out_dir), save_trajectory=False, save_video=False, info_on_video=True,
                         save_on_reset=False, save_video_trigger=lambda _steps: self._writer is not None,
                         video_fps=int(fps or round(u.control_freq / self.frame_every)) or 1)
        self._save_video = True      # after __init__: the folder is made when the first video starts
        self.out_dir = Path(out_dir)
        self.pending = list(episodes)
        self.quality = quality
        self.on_saved = on_saved
        self.stage_names = tuple(getattr(u, "stage_names", ()))
        self.saved: list[Path] = []
        self._episode = None
        self._tmp: Path | None = None
        self._frames = 0
        self._k = 0

    # ------------------------------------------------------------------ gym API
    def reset(self, *args, seed=None, options=None, **kwargs):
        self.finish()                # the episode before has ended: its video is complete
        ep = self.pending[0] if self.pending and seed is not None and int(np.asarray(seed).reshape(-1)[0]) \
            == self.pending[0].seed else None
        obs, info = super().reset(*args, seed=seed, options=options, **kwargs)
        if ep is not None:
            self.pending.pop(0)
            self._start(ep)
        return obs, info

    def step(self, action):
        if self._writer is None:
            return super().step(action)      # not recording: RecordEpisode passes the step through
        # RecordEpisode.step's video part, with the overlay built here: under numpy 2.4 its own
        # (``float()`` of the (1,) reward, ``extract_scalars_from_info``) fails or drops every value
        capture = self._k % self.frame_every == 0
        if capture and self._video_steps == 0:
            self.render_images.append(self.capture_image())         # the reset state
        obs, rew, terminated, truncated, info = gym.Wrapper.step(self, action)
        self._k += 1
        self._elapsed_record_steps += 1
        if capture:
            self._video_steps += 1
            self.render_images.append(self.capture_image(info) if self.info_on_video else self.capture_image())
        self._drain()
        return obs, rew, terminated, truncated, info

    def capture_image(self, infos=None):
        if infos is not None:
            infos = overlay_lines(infos, self.stage_names, t=self._k * self.dt)
        return super().capture_image(infos)

    def close(self) -> None:
        self.finish()
        self._save_video = False     # RecordEpisode.close must not flush what it never buffered
        super().close()

    # ------------------------------------------------------------------ recording
    @property
    def recording(self) -> bool:
        return self._writer is not None

    def _start(self, episode) -> None:
        import imageio

        self.out_dir.mkdir(parents=True, exist_ok=True)
        stem = video_name(episode)[:-len(".mp4")]
        self._tmp = self.out_dir / f".{stem}.tmp-{os.getpid()}.mp4"
        self._writer = imageio.get_writer(str(self._tmp), fps=self.video_fps, quality=self.quality)
        self._episode, self._frames, self._k = episode, 0, 0
        self._video_steps = 0        # RecordEpisode takes the first frame (the reset state) at the first step
        self.render_images = []

    def _drain(self, writer=None) -> None:
        writer = writer or self._writer
        for img in self.render_images:
            writer.append_data(np.asarray(img))
            self._frames += 1
        self.render_images = []

    def finish(self) -> Path | None:
        """Close the video being recorded and publish it (None if none was being recorded)."""
        if self._writer is None:
            return None
        writer, self._writer = self._writer, None
        self._drain(writer)
        writer.close()
        tmp, frames, ep = self._tmp, self._frames, self._episode
        self._tmp = self._episode = None
        if frames == 0:              # the episode ended before its first step (an error at reset)
            tmp.unlink(missing_ok=True)
            return None
        with open(tmp, "rb") as f:
            os.fsync(f.fileno())
        want = self.out_dir / video_name(ep)
        path = publish(tmp, want)
        if path != want:
            print(f"note: {want} exists and is kept; this video is {path.name}", file=sys.stderr, flush=True)
        self.saved.append(path)
        if self.on_saved is not None:
            self.on_saved(path, frames)
        return path

    def discard(self) -> None:
        """Drop the video being recorded (an episode that did not finish)."""
        if self._writer is None:
            return
        writer, self._writer = self._writer, None
        self.render_images = []
        try:
            writer.close()
        finally:
            if self._tmp is not None:
                self._tmp.unlink(missing_ok=True)
            self._tmp = self._episode = None
