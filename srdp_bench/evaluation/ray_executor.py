"""Episodes on Ray actors: ``python -m srdp_bench.eval --executor ray`` (optional extra ``distributed``).

:class:`ActorPool` keeps up to N actors (one CPU each) for one run directory. Each actor builds
one task env and one policy once, with the harness's own builder (``build``, from
``srdp_bench.eval``), then runs one episode per call with :func:`.runner.run_episode`. The driver
hands every idle actor the next episode and gets each row back as soon as it exists:
:meth:`ActorPool.run` is the ``run`` of :func:`.session.run_spec_with`, which appends the row to
the run's ``episodes.jsonl`` (:func:`.rows.append_row`) on the driver. The rows equal a local
run's but for ``wall_s`` (s).

An actor that dies (process killed, node lost, out of memory) loses only the episode it was
running: a fresh actor replaces it and runs that episode once more; if that actor dies too, the
episode gets an error row (:func:`.runner.lost_episode_row`, ``error.where == "ray.actor"``). The
row of a retried episode lists the lost attempts in ``earlier_errors``. An actor that cannot start
(its env or policy does not build on its node) stops the run with :class:`RayExecutorError`.

The checkpoint is read on every node from its absolute path on the driver, so each node needs the
file at that path (a shared folder or a copy); an actor whose file there has another SHA-256 than
the driver's refuses to start.
"""

from __future__ import annotations

import contextlib
import platform
import time
from collections import deque
from dataclasses import replace
from pathlib import Path
from typing import Callable

from srdp_bench import MissingExtraError

from .protocol import Episode
from .runner import advance_bar, lost_episode_row, run_episode
from .session import RunSpec, earlier_errors

INSTALL_HINT = "pip install 'srdp-bench[distributed]'"
LOST_WHERE = "ray.actor"
TRIES = 2            # runs of an episode whose actor dies: the first and one retry on a fresh actor


class RayExecutorError(RuntimeError):
    """A cluster that cannot be joined or an actor that cannot start; the message is one line."""


def import_ray():
    """The ``ray`` module, or :class:`srdp_bench.MissingExtraError` saying how to install it."""
    try:
        import ray
    except ImportError:
        raise MissingExtraError(f"--executor ray needs Ray, which is not installed: {INSTALL_HINT}") from None
    return ray


@contextlib.contextmanager
def cluster(address: str | None):
    """``ray``, connected: to the cluster this process has already joined, else to ``address``
    (``auto`` or ``HOST:PORT``), else to a local cluster started here; disconnects (and stops a
    cluster it started) afterwards."""
    ray = import_ray()
    if ray.is_initialized():
        yield ray
        return
    try:
        ray.init(address=address)
    except (ConnectionError, ValueError) as exc:
        where = f"--ray-address {address}" if address else "--executor ray"
        raise RayExecutorError(f"{where}: cannot join the Ray cluster: {_one_line(exc, 300)}") from None
    try:
        yield ray
    finally:
        ray.shutdown()


def _one_line(exc: BaseException, limit: int = 2000) -> str:
    return " ".join(str(exc).split())[:limit] or type(exc).__name__


class EpisodeActor:
    """One env and one policy of run ``spec``, built once by :meth:`start`; :meth:`run` runs one episode.

    ``build(spec) -> (env, policy)`` raises an exception with a one-line message when it cannot
    build them; ``checkpoint`` is the checkpoint's absolute path (None: the policy's shipped one)
    and ``checkpoint_sha256`` its hash on the driver.
    """

    def __init__(self, spec: RunSpec, build: Callable, checkpoint: str | None, checkpoint_sha256: str | None):
        self.spec, self.build = spec, build
        self.checkpoint, self.checkpoint_sha256 = checkpoint, checkpoint_sha256
        self.env = self.policy = self.task_info = None

    def start(self):
        """Build env and policy; ``(TaskInfo, None)``, or ``(None, why)`` when they do not build here."""
        import torch

        from srdp_bench.provenance import sha256_file

        from .runner import TaskInfo

        torch.set_num_threads(1)
        host = platform.node()
        if self.checkpoint:
            if not Path(self.checkpoint).is_file():
                return None, f"--checkpoint {self.checkpoint}: no such file on node {host} (every node needs it there)"
            if sha256_file(self.checkpoint) != self.checkpoint_sha256:
                return None, (f"--checkpoint {self.checkpoint}: the file on node {host} differs from the driver's "
                              f"(SHA-256 {self.checkpoint_sha256})")
        try:
            self.env, self.policy = self.build(replace(self.spec, checkpoint=self.checkpoint))
            self.task_info = TaskInfo.from_env(self.spec.task, self.env)
        except Exception as exc:  # noqa: BLE001 - reported to the driver, which stops the run
            return None, f"on node {host}: {_one_line(exc, 500)}"
        return self.task_info, None

    def run(self, episode: Episode) -> dict:
        """The row of ``episode`` (status ``ok``, or ``error`` when the policy or env raised)."""
        sp = self.spec
        return run_episode(self.env, self.policy, episode, task_info=self.task_info, workflow=sp.workflow,
                           prompting=sp.prompting, meta=sp.row_meta(), max_steps=sp.max_episode_steps)


class ActorPool:
    """Up to ``workers`` :class:`EpisodeActor` s (1 CPU each) for run ``spec`` on the connected
    cluster ``ray``; a context manager that kills its actors on exit."""

    def __init__(self, ray, spec: RunSpec, build: Callable, workers: int, *, progress: bool = False):
        from srdp_bench.provenance import sha256_file

        self.ray, self.spec, self.workers, self.progress = ray, spec, max(int(workers), 1), progress
        ckpt = str(Path(spec.checkpoint).resolve()) if spec.checkpoint else None
        self._args = (spec, build, ckpt, sha256_file(ckpt) if ckpt else None)
        self._actor = ray.remote(num_cpus=1, max_restarts=0, max_task_retries=0)(EpisodeActor)
        self._starting: dict = {}      # start() ref -> (actor, episode it must run first or None)
        self._busy: dict = {}          # run() ref -> (actor, episode, perf_counter at submit)
        self._idle: list = []
        self.task_info = None
        self.lost = 0                  # actors that died while running an episode

    def __enter__(self) -> "ActorPool":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Kill every actor of the pool (idle, starting or busy)."""
        actors = [*self._idle, *(a for a, _ in self._starting.values()), *(a for a, _, _ in self._busy.values())]
        self._idle, self._starting, self._busy = [], {}, {}
        for a in actors:
            self.ray.kill(a, no_restart=True)

    def _spawn(self, first: Episode | None = None) -> None:
        actor = self._actor.remote(*self._args)
        self._starting[actor.start.remote()] = (actor, first)

    def _submit(self, actor, episode: Episode) -> None:
        self._busy[actor.run.remote(episode)] = (actor, episode, time.perf_counter())

    def _started(self, ref) -> None:
        actor, first = self._starting.pop(ref)
        what = f"Ray actor for {self.spec.task}/{self.spec.policy}"
        try:
            info, why = self.ray.get(ref)
        except self.ray.exceptions.RayError as exc:
            raise RayExecutorError(f"{what} died while starting: {_one_line(exc, 300)}") from None
        if why:
            raise RayExecutorError(f"{what}: {why}")
        self.task_info = info
        if first is not None:
            self._submit(actor, first)
        else:
            self._idle.append(actor)

    def run(self, episodes: list[Episode], on_row: Callable[[dict], None]) -> None:
        """Run ``episodes`` on the actors; ``on_row`` gets each row (in finishing order) on arrival."""
        ray, sp = self.ray, self.spec
        queue = deque(episodes)
        losses: dict = {}              # episode key -> earlier_errors entries of its lost runs
        rows: list[dict] = []
        bar = None
        if self.progress:
            from tqdm import tqdm

            bar = tqdm(total=len(episodes), desc=f"{sp.task}/{sp.policy} ray x{self.workers}", unit="ep",
                       dynamic_ncols=True)
        try:
            while queue or self._busy or any(f is not None for _, f in self._starting.values()):
                pinned = sum(f is not None for _, f in self._starting.values())
                want = min(self.workers, len(queue) + len(self._busy) + pinned)
                while len(self._idle) + len(self._busy) + len(self._starting) < want:
                    self._spawn()
                while queue and self._idle:
                    self._submit(self._idle.pop(), queue.popleft())
                (ref,), _ = ray.wait([*self._busy, *self._starting], num_returns=1)
                if ref in self._starting:
                    self._started(ref)
                    continue
                actor, ep, t0 = self._busy.pop(ref)
                key = ep.key()
                try:
                    row = ray.get(ref)
                    self._idle.append(actor)
                except ray.exceptions.RayError as exc:
                    ray.kill(actor, no_restart=True)
                    self.lost += 1
                    row = lost_episode_row(ep, self.task_info, workflow=sp.workflow, meta=sp.row_meta(),
                                           where=LOST_WHERE, error=exc, wall_s=time.perf_counter() - t0)
                    if len(losses.get(key, [])) + 1 < TRIES:        # once more, first thing on a fresh actor
                        losses[key] = [*losses.get(key, []), *earlier_errors(row)]
                        self._spawn(first=ep)
                        continue
                if key in losses:
                    row["earlier_errors"] = losses[key]
                on_row(row)
                rows.append(row)
                advance_bar(bar, rows)
        finally:
            if bar is not None:
                bar.close()
