"""Goal attraction (sec. 3.5): f_p = w m_p (v_d e_pg - v_p) / tau.

e_pg is the scene's goal direction field interpolated at the particle (straight line to the
nearest goal, rasterised once); tau is a time (s) so that substepping leaves the force unchanged.
"""

from __future__ import annotations

import torch

from crowdflow.mpm.forces.base import Contribution, ForceContext


def contribution(ctx: ForceContext) -> Contribution:
    p, s = ctx.params, ctx.state
    e = ctx.static_p[:, :2]
    vd = p.desired_speed
    if isinstance(vd, torch.Tensor) and vd.ndim:
        vd = vd.unsqueeze(-1)
    desired = e * (vd / e.norm(dim=-1, keepdim=True).clamp_min(1e-6))  # interpolated unit vectors shrink
    w_m = (ctx.mass * (p.goal_weight / p.goal_tau)).unsqueeze(-1)
    return Contribution(force=w_m * (desired - s.v))
