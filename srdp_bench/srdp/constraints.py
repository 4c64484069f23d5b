"""Roughness-consistency and feasibility constraints on the (F, v) part of an action chunk.

The paper's Section "Roughness-Constrained Diffusion Sampling", as a library the SRDP sampler calls
(tensors in, tensors out, batched over chunks, CPU torch; no env access). ``docs/srdp-constraints.md``
has the formulation, the solver choice and measured timings.

Inputs shared by every function:

* ``F``, ``v``: (B, H) physical normal force (N) and feed (m/s) of B chunks of horizon H;
* ``stage_idx``: (B,) long, each chunk's stage as an index into the task's *full* stage table (the
  label the stage model infers); chunks of non-process stages are left alone (zero energy,
  projection skipped);
* ``table``: :class:`srdp_bench.process_model.StageTable` from ``ProcessModel.table()``: the
  calibrated law folded at each stage's preset spindle speed and the stage's bands and rates;
* ``prev``: optional (B, 2) last *executed* (F_0, v_0) per chunk; the rate limits then include
  t = 1 against it. A row with a non-finite entry (or ``prev=None``) has no link.

Energies (:func:`constraint_energies`):

    E_R = sum_t w_t (log Ra_hat(F_t, omega_bar, v_t) - log Ra*)^2
    E_P = E_B + E_D, with each violation divided by its variable's band width (F_max - F_min or
          v_max - v_min) so force and feed terms are commensurate and close to the min-max
          normalised action units the sampler works in:
    E_B = sum_t [F_t - F_max]_+^2 + [F_min - F_t]_+^2 + (same for v)          (scaled)
    E_D = sum_t [|F_t - F_{t-1}| - r_F dt]_+^2 + [|v_t - v_{t-1}| - r_v dt]_+^2  (scaled), t=1 vs prev

Guidance (:func:`guidance_step`) works on the sampler's normalised action tensor x (B, H, A):
x <- x - gamma_R dE_R/dx - gamma_P dE_P/dx, the gradients taken by autograd through the
normaliser's ``unnormalize`` (an affine map: dE/dx = dE/dF * (F_max - F_min)_data / 2 for min-max;
:func:`grad_to_normalised` gives that chain rule explicitly).

Projection (:class:`ChunkProjector`, :func:`project_chunk`): per chunk

    min  ||log F - log F^(0)||^2 + ||log v - log v^(0)||^2
    s.t. |alpha log F_t + gamma log v_t - b| <= tol_R                    (Omega_R, linear)
         log F_min <= log F_t <= log F_max, log v_min <= log v_t <= log v_max   (bounds, linear)
         |F_t - F_{t-1}| <= r_F dt, |v_t - v_{t-1}| <= r_v dt, t = 1..H      (rates, F_0, v_0 = prev)

The rate limits are linear in F, not in log F, and the set they cut out of (log F, log v) space is
not convex (neither is the roughness band in (F, v) space), so no exact convex QP exists in either
space. The projection is solved in (log F, log v), where the band and the bounds are exact linear
rows, in up to three steps:

1. the problem without rate rows separates per step into a 2-D projection onto box ∩ strip,
   solved exactly in closed form (:func:`project_box_strip`); if that point meets the exact rate
   limits it is the answer (it is optimal for a relaxation and feasible for the full problem);
2. otherwise a short convex-concave sequence of QPs: |X_t - X_{t-1}| <= r dt is
   x_t <= phi(x_{t-1}) and x_{t-1} <= phi(x_t) with phi(x) = log(e^x + r dt) convex, and each QP
   replaces phi by its tangent at the last iterate. The tangent lies below phi, so every QP
   solution meets the *exact* rate limits and the objective never increases; the sequence stops
   when re-linearising can gain less than ``sqp_tol`` of the objective (typically 1-2 QPs). Each
   QP is solved by DAQP, a dense dual active-set solver, warm-started from the previous QP's
   multipliers (OSQP answers a QP DAQP cannot settle). The first step's limits against
   (F_0, v_0) are exact constant bounds;
3. if Omega (or its inner approximation) is empty, the same sequence with L1 slacks on the
   roughness and rate rows (weight ``slack_weight``; the bounds stay hard): the result is inside the
   bands with the least weighted violation, nearest to the input among those, and is flagged
   ``infeasible``; OSQP solves these slack QPs.

Every result is checked against the exact constraints in physical units (``violation``).

The library is five modules, and this one re-exports their public names (import from here):
:mod:`.constraint_config` (:class:`ConstraintConfig`, :class:`ActionLayout`, solver constants),
:mod:`.guidance` (energies, :class:`GuidancePlan`, :func:`guidance_step`), :mod:`.closed_form`
(projection data types, exact violations, the closed-form bands-and-strip projection),
:mod:`.qp_backends` (the QPs of the rate-limited projection) and :mod:`.projector`
(:class:`ChunkProjector`, :class:`ProjectionPlan`, :func:`project_actions`, :func:`project_chunk`).
"""

from .constraint_config import (  # noqa: F401
    LOG_FLOOR_LOG, OSQP_SOLVED, SLACK_CURVATURE, HARD_MAX_ITER, OSQP_CHECK_EVERY, CLEAN_TOL, RATE_MARGIN,
    Normaliser, ActionLayout, ConstraintConfig,
)
from .guidance import (  # noqa: F401
    Energies, predicted_log_ra, constraint_energies, grad_to_normalised, GuidanceInfo, AffineColumns,
    GuidancePlan, guidance_step,
)
from .closed_form import (  # noqa: F401
    ProjectionResult, ChunkParams, violations, rate_violation, exact_violation, project_box_strip,
)
from .projector import (  # noqa: F401
    ChunkProjector, ProjectionPlan, project_chunk, ProjectionRecord, project_actions,
)
