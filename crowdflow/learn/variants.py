"""Model variants of CrowdMPM, the paper's ablation ladder, read from `configs/models/*.toml`
(built in, or a user's: see crowdflow.resources).

    fluid          BaselineI: weakly compressible fluid, one global eps (learned scalar)
    fluid-learned  II: eps per particle and step from NN_eps
    crowd          III: + exponential resistance with k per particle from NN_k (eq. 10-11)
    crowd-active   IV: + alignment alpha (m v) with alpha = NN_alpha(v) (eq. 13)
    full           + stochastic residual from the conditional VAE (eq. 14)

Material scales are given relative to the particle radius r_p so one config serves pixel and
metre data: eps0 = eps_scale * rho r_p^2 (mass s-2), k0 = k_scale * rho r_p^3 (force units),
with rho = 1 (mass per area). The research code's drill values (eps0 = 2000 at r_p = 20 px)
give eps_scale = 5 s-2. Unknown keys are errors that list the valid ones.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from pathlib import Path
from typing import Any

from crowdflow import resources
from crowdflow.errors import BadInput, require_file
from crowdflow.io.tomlfile import read_toml
from crowdflow.nn.alpha import AlphaNetConfig
from crowdflow.nn.cvae import CVAEConfig
from crowdflow.nn.eps_k import ParticleNetConfig

EPS_GLOBAL = "global"
EPS_LEARNED = "learned"
GOAL_FIXED = "fixed"  # the goal relaxation's rate and desired speed as set (crowdflow.learn.model.GOAL_*)
GOAL_LEARNED = "learned"  # both learned (log-scalars) where the scene has the goal force
SPEED_TRAINING = "training"  # the goal's desired speed: the training fields' mean speed per cell
SPEED_OBSERVED = "observed"  # ... what the crowd did in the frames before the start (the training field where unseen)


@dataclass(frozen=True, kw_only=True)
class MaterialConfig:
    """Attributes:
        eps_scale: eps0 / (rho r_p^2), s-2 (eq. 9; ref. code eps0 = 2000 at r_p = 20 px -> 5).
        k_scale: k0 / (rho r_p^3), s-2 (eq. 10).
        r_a_factor: incompressible radius r_a / r_p.
        r_b_factor: comfort radius r_b / r_p (> r_a_factor); d_c = 2 (r_b - r_a).
        gamma: wall damping of eq. 4.
        refine_sampling: correct the sampled people's G2P velocities so that their P2G gives back
            the observed field (a few fixed-point iterations; 0 = plain G2P).
    """

    eps_scale: float = 5.0
    k_scale: float = 2.0
    r_a_factor: float = 0.6
    r_b_factor: float = 1.0
    gamma: float = 1.0
    refine_sampling: int = 0


@dataclass(frozen=True, kw_only=True)
class TrainConfig:
    """Attributes:
        clip_s: training clip length, s (paper: 60 frames at 50 fps = 1.2 s).
        batch: clips per optimiser step (paper: 4).
        lr: Adam learning rate, decayed as lr 0.9^(epoch / lr_decay_epochs). The paper's 1e-4 left
            NN_eps / NN_k where they started in tens of steps (demo, `crowd`, 10 epochs of 8 clips:
            validation Errvel 21.12 -> 21.12 at 1e-4, 20.95 at 1e-3, 20.80 at 3e-3).
        lr_decay_epochs: the 50 of 0.9^(epoch / 50).
        stages: share of the epochs for (deterministic terms, CVAE on their residual, joint);
            variants without the CVAE train the deterministic terms all along.
        max_substep_cfl: a particle moves at most this many cells per substep.
        clips_per_epoch: clips drawn per epoch from the training fields (0 = every start frame).
        grad_clip: gradient norm clip.
    """

    clip_s: float = 1.2
    batch: int = 4
    lr: float = 3e-3
    lr_decay_epochs: float = 50.0
    stages: tuple[float, float, float] = (0.5, 0.25, 0.25)
    max_substep_cfl: float = 0.25
    clips_per_epoch: int = 16
    grad_clip: float = 1.0


@dataclass(frozen=True, kw_only=True)
class Variant:
    """One model variant: which terms it has and how big its networks are.

    Attributes:
        name: `fluid`, `fluid-learned`, `crowd`, `crowd-active` or `full`.
        description: one line for `--help` and tables.
        eps: `global` (one learned scalar) or `learned` (NN_eps).
        repulsion: exponential resistance with k from NN_k (eq. 10-11).
        alignment: NN_alpha's alignment force (eq. 13).
        residual: the CVAE's stochastic residual (eq. 14).
        goal: `learned` (the goal relaxation's rate 1/tau and a factor on its desired speed are learned)
            or `fixed` (as set in crowdflow.learn.model).
        goal_speed: where the goal force's desired speed field comes from: `training` (the training
            fields' mean speed per cell) or `observed` (each rollout's own: the mean speed per cell of
            the observed frames up to its start, `crowdflow.learn.desired`; the training field where
            they show nothing).
    """

    name: str
    description: str = ""
    eps: str = EPS_LEARNED
    repulsion: bool = False
    alignment: bool = False
    residual: bool = False
    goal: str = GOAL_LEARNED
    goal_speed: str = SPEED_TRAINING
    material: MaterialConfig = field(default_factory=MaterialConfig)
    train: TrainConfig = field(default_factory=TrainConfig)
    eps_net: ParticleNetConfig = field(default_factory=ParticleNetConfig)
    k_net: ParticleNetConfig = field(default_factory=ParticleNetConfig)
    alpha_net: AlphaNetConfig = field(default_factory=AlphaNetConfig)
    cvae: CVAEConfig = field(default_factory=CVAEConfig)

    @property
    def stochastic(self) -> bool:
        return self.residual

    def to_dict(self) -> dict[str, Any]:
        """A plain dict (TOML / JSON shaped) that `variant_from_dict` reads back."""
        def conv(obj):
            if hasattr(obj, "__dataclass_fields__"):
                return {f.name: conv(getattr(obj, f.name)) for f in fields(obj)}
            if isinstance(obj, tuple):
                return list(obj)
            return obj
        return conv(self)


_SECTIONS = {"material": MaterialConfig, "train": TrainConfig, "eps_net": ParticleNetConfig,
             "k_net": ParticleNetConfig, "alpha_net": AlphaNetConfig, "cvae": CVAEConfig}


# the number keys of a model config that may be 0 (all others must be > 0), and those with an upper bound
_MAY_BE_ZERO = {"refine_sampling", "kl_weight", "gamma"}
_AT_MOST = {"gamma": (2.0, "1 removes the velocity into a wall, 2 reflects it"),
            "output_range": (0.99, "the factor 1 + range tanh(.) stays positive below 1")}


def _check_range(value, where: str, name: str, default) -> None:
    """BadInput for a number key out of its range: finite, > 0 (>= 0 for _MAY_BE_ZERO), whole for a whole-number
    default, at most _AT_MOST's bound (a negative lr crashed torch's Adam; lr = 0 trained nothing)."""
    top, why = _AT_MOST.get(name, (math.inf, ""))
    zero = name in _MAY_BE_ZERO
    whole = isinstance(default, int)
    ok = math.isfinite(value) and (value >= 0 if zero else value > 0) and value <= top
    if not ok or (whole and not float(value).is_integer()):
        span = (">= 0" if zero else "> 0") + (f" and at most {top:g} ({why})" if math.isfinite(top) else "")
        raise BadInput(f"{where} = {value!r} must be {'a whole number' if whole else 'a number'} {span}",
                       f"e.g. {name} = {default!r}")


def _build(cls, data: dict, where: str):
    if not isinstance(data, dict):
        raise BadInput(f"{where} must be a table, not {type(data).__name__}")
    valid = {f.name: f for f in fields(cls)}
    unknown = sorted(set(data) - set(valid))
    if unknown:
        raise BadInput(f"{where}: unknown key(s) {', '.join(unknown)}", f"valid keys: {', '.join(sorted(valid))}")
    out = {}
    for name, value in data.items():
        default = getattr(cls(), name) if name not in ("name",) else None
        if isinstance(default, tuple):
            value = tuple(value) if isinstance(value, (list, tuple)) else value
            if not isinstance(value, tuple):
                raise BadInput(f"{where}.{name} = {value!r} must be a list", f"e.g. {name} = {list(default)}")
            if cls in _NETS:
                _check_sizes(value, f"{where}.{name}", default)
        elif isinstance(default, bool):
            if not isinstance(value, bool):
                raise BadInput(f"{where}.{name} must be true or false, not {value!r}")
        elif isinstance(default, (int, float)) and not _is_number(value):
            raise BadInput(f"{where}.{name} must be a number, not {value!r}")
        elif isinstance(default, int) and cls in _NETS:
            _check_sizes((value,), f"{where}.{name}", default)
        elif isinstance(default, (int, float)):
            _check_range(value, f"{where}.{name}", name, default)
        out[name] = value
    return cls(**out)


_NETS = (ParticleNetConfig, AlphaNetConfig, CVAEConfig)  # their whole numbers are layer sizes and counts
MAX_SIZE = 4096  # channels of one layer (and cells of a kernel, decoders, ...)


def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)


def _check_sizes(values: tuple, where: str, default: Any) -> None:
    """Channel counts and sizes of a network: whole numbers from 1 to MAX_SIZE (a list of them not empty)."""
    ok = bool(values) and all(isinstance(v, int) and not isinstance(v, bool) and 1 <= v <= MAX_SIZE for v in values)
    if not ok:
        shown = list(values) if isinstance(default, tuple) else values[0]
        example = list(default) if isinstance(default, tuple) else default
        raise BadInput(f"{where} = {shown!r} must be {'a list of ' if isinstance(default, tuple) else ''}"
                       f"whole numbers from 1 to {MAX_SIZE}", f"e.g. {where.rsplit('.', 1)[-1]} = {example}")


def variant_from_dict(data: dict[str, Any], *, where: str = "model config") -> Variant:
    """Build a Variant from a parsed TOML table; unknown keys and bad values are BadInput."""
    data = dict(data)
    top = {f.name for f in fields(Variant)}
    unknown = sorted(set(data) - top)
    if unknown:
        raise BadInput(f"{where}: unknown key(s) {', '.join(unknown)}", f"valid keys: {', '.join(sorted(top))}")
    if "name" not in data:
        raise BadInput(f"{where} has no `name`", "add name = \"...\"")
    for key in ("name", "description"):
        if key in data and not isinstance(data[key], str):
            raise BadInput(f"{where}: {key} = {data[key]!r} must be a string", f'e.g. {key} = "mine"')
    sections = {k: _build(cls, data.pop(k), f"{where} [{k}]") for k, cls in _SECTIONS.items() if k in data}
    for key in ("repulsion", "alignment", "residual"):
        if key in data and not isinstance(data[key], bool):
            raise BadInput(f"{where}: {key} must be true or false, not {data[key]!r}")
    if data.get("eps", EPS_LEARNED) not in (EPS_GLOBAL, EPS_LEARNED):
        raise BadInput(f"{where}: eps = {data['eps']!r}", f"use \"{EPS_GLOBAL}\" or \"{EPS_LEARNED}\"")
    if data.get("goal", GOAL_LEARNED) not in (GOAL_FIXED, GOAL_LEARNED):
        raise BadInput(f"{where}: goal = {data['goal']!r}", f"use \"{GOAL_FIXED}\" or \"{GOAL_LEARNED}\"")
    if data.get("goal_speed", SPEED_TRAINING) not in (SPEED_TRAINING, SPEED_OBSERVED):
        raise BadInput(f"{where}: goal_speed = {data['goal_speed']!r}",
                       f"use \"{SPEED_TRAINING}\" or \"{SPEED_OBSERVED}\"")
    variant = Variant(**data, **sections)
    m = variant.material
    if not (m.r_b_factor > m.r_a_factor > 0):
        raise BadInput(f"{where}: need r_b_factor > r_a_factor > 0 (got {m.r_b_factor}, {m.r_a_factor})")
    t = variant.train
    if len(t.stages) != 3 or any(s < 0 for s in t.stages) or sum(t.stages) <= 0:
        raise BadInput(f"{where} [train]: stages must be three non-negative shares, got {list(t.stages)}")
    if t.clip_s <= 0 or t.batch < 1:
        raise BadInput(f"{where} [train]: clip_s must be > 0 and batch >= 1")
    return variant


def available_variants(config_dir: Path | None = None) -> list[str]:
    """Variant names: those of `config_dir`, else the built-in and user ones (crowdflow.resources)."""
    if config_dir is not None:
        return sorted(p.stem for p in Path(config_dir).glob("*.toml"))
    return resources.names("models")


def load_variant(name_or_path: str | Path, *, config_dir: Path | None = None) -> Variant:
    """A variant by name (`full`: configs/models/full.toml, a user's first) or from a TOML file path."""
    path = Path(name_or_path)
    if path.suffix != ".toml":
        entry = resources.find("models", str(name_or_path)) if config_dir is None else None
        path = Path(str(entry.path)) if entry else Path(config_dir or ".") / f"{name_or_path}.toml"
        if not path.is_file():
            names = ", ".join(available_variants(config_dir)) or "(none found)"
            raise BadInput(f"unknown model variant '{name_or_path}'", f"choose one of: {names}")
    require_file(path, "model config", "pass a variant name or an existing .toml")
    data = read_toml(path, what=str(path), hint="fix the model config")
    return variant_from_dict(data, where=str(path.name))
