"""The evaluation harness (``python -m srdp_bench.eval``), one job per module.

* :mod:`.protocol` — protocol file (groups x trials, seeds, workflows, step limits), shards.
* :mod:`.runner` — the episode loop, prompting, constraint monitoring; ``evaluate_policy``.
* :mod:`.rows` — per-episode JSONL rows: atomic append, resume repair, shard merge.
* :mod:`.metrics` — aggregates from rows (``summarize``), Wilson intervals.
* :mod:`.tables` — Markdown tables (paper layout); :mod:`.plots` — PNG figures.
* :mod:`.session` — run directories: fresh/resume, manifests, worker processes, final outputs.
* :mod:`.video` — MP4 recording of the first episodes (``--video N``) with the process overlay.
* :mod:`.ray_executor` — episodes on Ray actors (``--executor ray``; extra ``distributed``).

Library entry points for training code: ``runner.evaluate_policy`` and ``metrics.summarize``.
"""
