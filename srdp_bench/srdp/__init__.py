"""SRDP: stage-aware, roughness-constrained diffusion policy (the paper's method).

``constraints`` holds the process-constraint machinery the sampler calls: the roughness-consistency
and feasibility energies with their guidance step, and the minimum-change projection onto
Omega = Omega_R ∩ Omega_P. It is torch in, torch out, batched, and touches no env.
"""
