"""The leaderboard: validated run records recomputed from their per-episode rows.

Modules: :mod:`.record` (constants, derived content, building a record from a run), :mod:`.store`
(locked, create-exclusive writes: ``add``), :mod:`.validate`, :mod:`.render` (README and
``refresh``), :mod:`.doc_blocks` (the docs' generated blocks), :mod:`.reproduce` (a run against a
record), :mod:`.cli`. This package re-exports their public names.

    python -m srdp_bench.leaderboard add runs/expert_all [--run-id ID] [--command "python -m ..."]
    python -m srdp_bench.leaderboard add runs/expert_again --supersedes OLD_RUN_ID   # a re-measurement
    python -m srdp_bench.leaderboard validate [PATH ...]       # default: leaderboard/
    python -m srdp_bench.leaderboard render                    # writes leaderboard/README.md and the
                                                               # generated blocks of README.md, docs/results.md
    python -m srdp_bench.leaderboard refresh                   # recompute summaries after a metrics change
    python -m srdp_bench.leaderboard reproduce runs/mine --record RUN_ID   # rows identical to a record's?

Layout (``leaderboard/``):

* ``schema/run-record.schema.json``: the JSON Schema (draft 2020-12, no extra fields) of a record;
* ``runs/<run-id>.json``: one record per run (one policy under one protocol on one or more tasks);
* ``runs/<run-id>.rows.jsonl.gz``: that run's per-episode rows (the harness's ``episodes.jsonl``
  rows of every task, protocol order, one compact JSON object per line), gzip-compressed;
* ``README.md``: the rendered tables (:func:`render_markdown`).

Rendering this checkout's ``leaderboard/`` also rewrites the lines between the marker lines
:data:`BEGIN_GENERATED` and :data:`END_GENERATED` of the repository's ``README.md``
(:func:`readme_block`) and ``docs/results.md`` (:func:`results_block`), leaving everything else in
those files as it is (:func:`replace_generated`, :func:`render_files`).

A record's results are never copied from a run's ``summary.json``: :func:`build_record` computes
them from the rows with :func:`srdp_bench.evaluation.metrics.summarize` (the leaderboard keeps the
part of that summary that :func:`leaderboard_summary` selects), and :func:`validate` recomputes
them again, together with the rows' SHA-256 (of the decompressed text), the seed manifest hash and
every other field that follows from the rows. ``validate`` reports, naming the file and the field:
schema violations (missing/extra field, wrong type, bad enum value, ...), results that do not match
the rows, a rows file whose hash differs from the record's (tampered), a record whose file name is
not its run id, and duplicated runs (two records with one run id, with the same rows, or with the
same *identity* on a task without one superseding the other).

A record's identity on a task (:func:`identities`) is what makes two records the same measurement:
policy, checkpoint hash, protocol (name, version, prompting), the task's seed plan and task
version. A second record with the identity of an earlier one (a re-measurement: other wall times,
other rows) is refused unless it names the earlier one in ``supersedes``; the rendered tables then
show only the newer one. Records with error rows, and incomplete ones, are marked and ranked below
every complete run without errors.

``add`` is atomic and safe to run concurrently: it takes an exclusive ``flock`` on ``runs/``,
refuses a run id that exists, rows identical to an existing record's or an identity taken by a
record it does not supersede, writes the rows file and then the record, each through a temporary
file linked into place (create-exclusive). ``refresh`` rewrites (atomically) the summaries of
records whose rows give other figures under the current metrics; rows, hashes and provenance stay.

Provenance comes from the run's ``run.json`` ``provenance`` (:func:`srdp_bench.provenance.collect`
layout) where the harness recorded it; what it did not record is captured when the run is added
and listed in ``provenance.captured_at_add`` (the README marks such records).
"""

from srdp_bench import provenance as PV  # noqa: F401  (re-exported: tests and scripts reach it here)

from .record import (  # noqa: F401
    FORMAT, FORMAT_VERSION, REPO_ROOT, SCHEMA_PATH, RUNS, ROWS_SUFFIX, ABLATION_PROTOCOLS, HOLD_ENV,
    default_root, LeaderboardError, Problem, leaderboard_summary, rows_text, parse_rows_text, seed_manifest,
    seed_manifest_sha256, derive, IDENTITY_FIELDS, identities, build_record,
)
from .store import (  # noqa: F401
    record_json, add,
)
from .validate import (  # noqa: F401
    check_schema, superseded, validate,
)
from .render import (  # noqa: F401
    load_records, render_markdown, render, render_files, refresh,
)
from .doc_blocks import (  # noqa: F401
    BEGIN_GENERATED, END_GENERATED, GENERATED_DOCS, readme_block, results_block, replace_generated, generated_docs,
)
from .reproduce import compare, record_rows, run_rows  # noqa: F401
from .cli import (  # noqa: F401
    AddCmd, ValidateCmd, RefreshCmd, RenderCmd, ReproduceCmd, main,
)
