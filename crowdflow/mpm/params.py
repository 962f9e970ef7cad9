"""Material and force parameters of a step, passed by the caller (hand-set or from networks).

Every per-particle field may be a scalar tensor (one value for everyone) or an [N] tensor; the
learned model's NN_eps / NN_k give new [N] tensors every step, so nothing here is cached.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import torch

STRESS = "stress"
REPULSION = "repulsion"
GOAL = "goal"
CENTRIPETAL = "centripetal"


@dataclass(frozen=True, kw_only=True)
class MaterialParams:
    """Crowd-material parameters (He et al., CVPR 2025, "Learning Extremely High Density Crowds as
    Active Matters", sec. 3.3-3.5).

    Attributes:
        eps: [N] or scalar, Young's modulus epsilon of the weakly compressible stress (eq. 9),
            mass / (length s^2) (paper: eps0 = 2000 for the drill data).
        k: [N] or scalar, strength k of the exponential resistance (eq. 10), force units
            (paper: k0 = 3).
        r_a: [N] or scalar, incompressible radius (space units).
        r_b: [N] or scalar, comfort radius (space units), > r_a; d_c = 2 (r_b - r_a).
        goal_weight: [N] or scalar, w_ext of the goal attraction (ref. code 0.03).
        goal_tau: relaxation time tau of the goal attraction, s (the paper's 1/tau = 1/dt at its
            dt = 0.02 s; a time here so that substepping does not change the force).
        desired_speed: [N] or scalar v_d, space units s-1 (ref. code: each person's initial speed).
        centripetal_weight: [N] or scalar, weight of m |v|^2 / r towards the scene's centre.
        gamma: boundary damping of eq. 4 (1 removes the whole velocity into a wall).
        log_floor: smallest d of eq. 10, so -log(d) <= -log(log_floor) as people touch or overlap.
        terms: the material terms computed (`stress`, `repulsion`); body forces come from the scene.
    """

    eps: torch.Tensor
    k: torch.Tensor
    r_a: torch.Tensor
    r_b: torch.Tensor
    goal_weight: torch.Tensor | float = 0.03
    goal_tau: float = 0.02
    desired_speed: torch.Tensor | float = 1.0
    centripetal_weight: torch.Tensor | float = 1.0
    gamma: float = 1.0
    log_floor: float = 1e-2
    terms: tuple[str, ...] = (STRESS, REPULSION)

    @classmethod
    def uniform(cls, *, eps: float = 2000.0, k: float = 3.0, r_a: float, r_b: float, dtype=torch.float32,
                device=None, requires_grad: bool = False, **others) -> MaterialParams:
        """One value for every particle, as scalar tensors (optionally leaves for autograd)."""
        def t(val):
            return torch.tensor(float(val), dtype=dtype, device=device, requires_grad=requires_grad)
        return cls(eps=t(eps), k=t(k), r_a=torch.tensor(float(r_a), dtype=dtype, device=device),
                   r_b=torch.tensor(float(r_b), dtype=dtype, device=device), **others)

    def replace(self, **changes) -> MaterialParams:
        return replace(self, **changes)
