"""Centripetal force (sec. 3.5): f_p = w m_p |v_p|^2 / r towards the scene's centre (circling crowds).

r = |x_p - centre| is floored at one cell so the force stays bounded at the centre.
"""

from __future__ import annotations

import torch

from crowdflow.mpm.forces.base import Contribution, ForceContext


def contribution(ctx: ForceContext) -> Contribution:
    s, p = ctx.state, ctx.params
    c = torch.tensor(ctx.scene.centre, dtype=s.x.dtype, device=s.x.device)
    to_c = c - s.x
    r = to_c.norm(dim=-1).clamp_min(ctx.scene.grid.dx)
    w = torch.as_tensor(p.centripetal_weight, dtype=s.x.dtype, device=s.x.device)
    mag = w * ctx.mass * (s.v**2).sum(-1) / r
    return Contribution(force=(mag / r).unsqueeze(-1) * to_c)
