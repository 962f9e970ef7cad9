"""What `eval` runs on when the user names little: explicit files, a dataset, or the cache.

Resolution, each choice said on a status line:
- `--fields F.nc [--flow F.h5] [--model M.pt ...]`: those files;
- `--dataset NAME`: the dataset's fields (and flow) through its pipeline (`crowdflow.datasets`);
- nothing: the latest `train` artifact and the fields it was trained on; where no model was
  trained yet, the latest `grid` (or `synth`) artifact with the baselines alone.
The flow for Errflow is found the same way: the `extract` artifact a `grid` artifact came from.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from crowdflow.cache.store import Entry, Store
from crowdflow.errors import BadInput

FIELD_STAGES = ("grid", "synth")


@dataclass
class EvalInputs:
    """Attributes: fields / flow / train_fields: Path or Entry (flow, train_fields optional);
    models: model.pt paths or train Entries; label: a short description for the status line."""

    fields: Path | Entry
    flow: Path | Entry | None = None
    models: list[Path | Entry] = field(default_factory=list)
    train_fields: Path | Entry | None = None
    label: str = ""


def _artifact_inputs(store: Store, entry: Entry, stages: tuple[str, ...]) -> list[Entry]:
    """The upstream artifacts of an entry that come from the given stages (from its manifest)."""
    found = []
    for desc in entry.manifest.get("inputs", {}).values():
        for d in desc if isinstance(desc, list) else [desc]:
            if isinstance(d, dict) and d.get("kind") == "artifact" and d.get("stage") in stages:
                e = store.load(d["stage"], d["key"])
                if e is not None:
                    found.append(e)
    return found


def flow_of(store: Store, fields_entry: Entry) -> Entry | None:
    """The extract artifact a grid artifact was made from, if it is still in the cache."""
    flows = _artifact_inputs(store, fields_entry, ("extract",))
    return flows[0] if flows else None


def _from_cache(store: Store, report) -> EvalInputs:
    model = store.latest("train")
    if model is not None:
        fields = _artifact_inputs(store, model, FIELD_STAGES)
        if not fields:
            raise BadInput(f"train artifact {model.short} names no fields artifact that is still in the cache",
                           "pass --fields FIELDS.nc, or retrain")
        fe = fields[-1]
        report(f"{'eval':<9}<- train {model.short}" + (f" ({model.manifest.get('label')})"
                                                        if model.manifest.get("label") else "")
               + f", its fields {fe.stage} {fe.short}, test split")
        return EvalInputs(fields=fe, flow=flow_of(store, fe), models=[model], label=fe.manifest.get("label", ""))
    for stage in FIELD_STAGES:
        fe = store.latest(stage)
        if fe is not None:
            report(f"{'eval':<9}<- {stage} {fe.short} ({fe.manifest.get('label', '')}); no train artifact: "
                   "baselines only")
            return EvalInputs(fields=fe, flow=flow_of(store, fe), label=fe.manifest.get("label", ""))
    raise BadInput(f"nothing to evaluate in the cache {store.root}",
                   "run `crowdflow train` (or `crowdflow grid`) first, or pass --fields FIELDS.nc")


def _from_dataset(store: Store, name: str, report) -> EvalInputs:
    try:
        from crowdflow import datasets
    except ImportError as exc:
        raise BadInput(f"--dataset {name}: this build has no dataset registry ({exc})",
                       "pass --fields FIELDS.nc instead") from exc
    resolve = getattr(datasets, "eval_inputs", None)
    if resolve is None:
        raise BadInput(f"--dataset {name}: the dataset registry cannot resolve eval inputs yet",
                       "pass --fields FIELDS.nc (and --flow FLOW.h5) instead")
    got: dict[str, Any] = resolve(name, store=store, report=report)
    return EvalInputs(fields=got["fields"], flow=got.get("flow"), models=list(got.get("models", [])),
                      label=name)


def resolve_eval_inputs(store: Store, *, dataset: str | None, models: list[Path], fields: Path | None,
                        flow: Path | None, train_fields: Path | None, report) -> EvalInputs:
    """Pick what to evaluate from the options and the cache (see the module docstring)."""
    if dataset is not None and fields is not None:
        raise BadInput("--dataset and --fields both name what to evaluate on", "pass one of them")
    for p, opt in ((fields, "--fields"), (flow, "--flow"), (train_fields, "--train-fields"), *[(m, "--model")
                                                                                                 for m in models]):
        if p is not None and not Path(p).is_file():
            raise BadInput(f"{opt} {p}: file not found", "check the path")
    if dataset is not None:
        got = _from_dataset(store, dataset, report)
    elif fields is not None:
        got = EvalInputs(fields=Path(fields), label=Path(fields).name)
    elif models:
        raise BadInput("--model needs the fields to evaluate on", "pass --fields FIELDS.nc or --dataset NAME")
    else:
        got = _from_cache(store, report)
    if models:
        got.models = [Path(m) for m in models]
    if flow is not None:
        got.flow = Path(flow)
    elif got.flow is not None:
        report(f"{'eval':<9}<- extract {got.flow.short} for Errflow")
    if train_fields is not None:
        got.train_fields = Path(train_fields)
    return got
