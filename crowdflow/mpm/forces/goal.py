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
    e = e / e.norm(dim=-1, keepdim=True).clamp_min(1e-6)  # interpolated unit vectors shrink
    vd = torch.as_tensor(p.desired_speed, dtype=s.x.dtype, device=s.x.device)
    w = torch.as_tensor(p.goal_weight, dtype=s.x.dtype, device=s.x.device)
    desired = vd.reshape(-1, 1) * e if vd.ndim else vd * e
    w_m = (w * ctx.mass / p.goal_tau).unsqueeze(-1)
    return Contribution(force=w_m * (desired - s.v))
