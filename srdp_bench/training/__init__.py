"""Training of diffusion-based policies: configuration, method registry, loop, checkpoints, resume.

``python -m srdp_bench.train --policy NAME --task T`` (see :mod:`srdp_bench.train`) looks up the
:class:`MethodTrainer` registered under ``NAME`` (``@register_trainer``; the built-in ones register
when :mod:`srdp_bench.baselines` is imported), parses that trainer's config class (a
:class:`TrainConfig` subclass, so a method adds its own fields), and runs :func:`train`:

* data: :class:`~srdp_bench.dataset.DemoDataset` windows, min-max normalisers fitted on the data;
* optimisation: AdamW (weight decay 1e-6, batch 64 as in the paper; peak lr 1e-3 rather than the
  paper's 1e-4, because the CPU budget allows ~6 epochs: docs/training.md), linear warm-up then
  cosine decay to 0 over ``steps``, EMA of the weights (what ships and what is evaluated);
* logging: tensorboard under ``<out>/tb`` (``train/loss``, ``train/lr``, ``train/samples_per_s``,
  ``eval/...``), a tqdm bar, ``<out>/summary.json``;
* checkpoints: ``<out>/last.pt`` every ``checkpoint_every`` steps and at the end (resumable: raw +
  EMA weights, optimizer, scheduler, RNG states, data position), ``<out>/final.pt`` at the end (EMA
  weights only, what ships; also written to ``--export``). Writes are atomic. ``--keep-every N``
  also keeps the export at every N steps as ``<out>/checkpoints/step-NNNNNNN.pt``, to evaluate
  after the fact (``srdp-learning-curves`` plots such evaluations).
* ``--resume`` continues from ``<out>/last.pt`` and reproduces the uninterrupted run exactly (same
  config required; the data order is a function of seed and epoch, the noise generator is restored).
* periodic evaluation (``--eval-every-epochs N``): the EMA policy through the evaluation harness
  (``srdp_bench.evaluation``, imported only then) on ``eval_episodes`` seeds from ``eval_seed``; the
  harness's rows go to ``<out>/eval/step-<N>.jsonl``.

A method implements :meth:`MethodTrainer.build_model` and :meth:`MethodTrainer.loss` (and, if it
is not plain DP, its policy class and extra checkpoint fields); the loop is shared.

Modules: :mod:`.config` (:class:`TrainConfig`), :mod:`.methods` (:class:`MethodTrainer`, the
registry, task facts), :mod:`.run` (:class:`Run`, :func:`train`); this package re-exports their names.
"""

from .config import (  # noqa: F401
    task_env_ids, TrainConfig, RESUME_FREE_FIELDS, SHIP_DTYPES, POSITION_TARGETS, TCP_KEYS, TOOL_MODE_DIMS,
    NORMALIZER_FIT_WINDOWS, CODEC_FIELDS,
)
from .methods import (  # noqa: F401
    MethodTrainer, register_method, _policy_factory, register_trainer, available_trainers, get_trainer,
    step_name, lr_lambda, epoch_permutation, task_state_layout, task_state_facts, workpiece_frame,
    STEP_PREFIX,
)
from .run import (  # noqa: F401
    protocol_version, current_task_version, _versions, _config_diff, _scalar_defaults, Run, _jsonable,
    eval_scalars, train,
)
