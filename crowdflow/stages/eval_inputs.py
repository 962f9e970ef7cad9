"""What `eval` runs on when the user names little: explicit files, a dataset, or the cache.

Resolution, each choice said on a status line:
- `--fields F.nc [--flow F.h5] [--model M.pt ...]`: those files (no --model: the baselines alone, said so);
- `--dataset NAME`: the dataset's fields (and flow) through its pipeline (`crowdflow.datasets`),
  in its own split: whole files (train on its train files, fit nothing on its test files) or each
  file in time by its fractions;
- nothing: the latest `train` artifact; trained on a dataset's split of whole files, that dataset
  as above, else the fields it was trained on; where no model was trained yet, the latest `grid` (or `synth`)
  artifact with the baselines alone.
The flow for Errflow is found the same way: the `extract` artifact a `grid` artifact came from.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

from crowdflow.cache.store import Entry, Store
from crowdflow.errors import BadInput, require_file

FIELD_STAGES = ("grid", "synth")


@dataclass
class EvalInputs:
    """Attributes: fields / flow / train_fields: Path or Entry (flow, train_fields optional), fields and
    train_fields a list of them for a dataset's split of files; val_fields: its validation files;
    models: model.pt paths or train Entries; label: a short description for the status line;
    dataset: the dataset evaluated on ("" for plain files)."""

    fields: Path | Entry | list
    flow: Path | Entry | None = None
    models: list[Path | Entry] = field(default_factory=list)
    train_fields: Path | Entry | list | None = None
    val_fields: list = field(default_factory=list)
    label: str = ""
    dataset: str = ""


def _artifact_inputs(store: Store, entry: Entry, stages: tuple[str, ...], *, name: str | None = None,
                     files: bool = False) -> list[Entry | Path]:
    """The upstream artifacts of an entry that come from the given stages (from its manifest).

    With files=True, user files it read (still present, under input `name`) count as well.
    """
    found: list[Entry | Path] = []
    for key, desc in entry.manifest.get("inputs", {}).items():
        if name is not None and key != name:
            continue
        for d in desc if isinstance(desc, list) else [desc]:
            if not isinstance(d, dict):
                continue
            if d.get("kind") == "artifact" and d.get("stage") in stages:
                e = store.load(d["stage"], d["key"])
                if e is not None:
                    found.append(e)
            elif files and d.get("kind") == "file" and Path(d.get("path", "")).is_file():
                found.append(Path(d["path"]))
    return found


def _describe(v: Entry | Path) -> str:
    return f"{v.stage} {v.short}" if isinstance(v, Entry) else str(v)


def flow_of(store: Store, fields_entry: Entry) -> Entry | None:
    """The extract artifact a grid artifact was made from, if it is still in the cache."""
    flows = _artifact_inputs(store, fields_entry, ("extract",))
    return flows[0] if flows else None


def _from_cache(store: Store, report) -> EvalInputs:
    model = store.latest("train")
    trained_on = model.manifest.get("params", {}).get("dataset") if model is not None else None
    if trained_on and model.manifest.get("params", {}).get("roles"):  # a dataset's split of whole files
        report(f"{'eval':<9}<- train {model.short} ({model.manifest.get('label', '')}), trained on dataset "
               f"{trained_on}")
        return _from_dataset(store, trained_on, report, models=[model])
    if model is not None:
        fields = _artifact_inputs(store, model, FIELD_STAGES, name="fields", files=True)
        if not fields:
            raise BadInput(f"train artifact {model.short} names no fields that are still there",
                           "pass --fields FIELDS.nc, or retrain")
        fe = fields[-1]
        if len(fields) > 1:
            report(f"{'eval':<9}[yellow]the model was trained on {len(fields)} fields; evaluating on the last[/]")
        report(f"{'eval':<9}<- train {model.short}" + (f" ({model.manifest.get('label')})"
                                                        if model.manifest.get("label") else "")
               + f", its fields {_describe(fe)}, test split")
        flow = flow_of(store, fe) if isinstance(fe, Entry) else None
        label = fe.manifest.get("label", "") if isinstance(fe, Entry) else fe.name
        return EvalInputs(fields=fe, flow=flow, models=[model], label=label)
    for stage in FIELD_STAGES:
        fe = store.latest(stage)
        if fe is not None:
            report(f"{'eval':<9}<- {stage} {fe.short} ({fe.manifest.get('label', '')}); no train artifact: "
                   "baselines only")
            return EvalInputs(fields=fe, flow=flow_of(store, fe), label=fe.manifest.get("label", ""))
    raise BadInput(f"nothing to evaluate in the cache {store.root}",
                   "run `crowdflow train` (or `crowdflow grid`) first, or pass --fields FIELDS.nc")


def _from_dataset(store: Store, name: str, report, models: list | None = None) -> EvalInputs:
    """The dataset's gridded videos (its chain found in the cache or run) in its own split, and its
    latest trained model (or `models`)."""
    from crowdflow.datasets import require_dataset

    ds = require_dataset(name)
    from crowdflow.stages.chain import dataset_grids

    grids = list(dataset_grids(ds, store=store, report=report))
    if not grids:
        raise BadInput(f"--dataset {name} resolved to no gridded video", "check `crowdflow datasets`")
    if models is None:
        from crowdflow.stages.train import dataset_key

        named = [e for e in store.entries("train") if e.manifest.get("params", {}).get("dataset") == name]
        keys = {c: dataset_key(name, correction=c) for c in (True, False)}  # of the dataset as it is now

        def current(params: dict) -> bool:  # (`datasets add --replace` changes its scene or horizon)
            key = keys[bool(params.get("correction", True))]
            return params.get("dataset_scene", key) == key
        found = [e for e in named if current(e.manifest.get("params", {}))]
        if found:
            report(f"{'eval':<9}<- train {found[-1].short} ({found[-1].manifest.get('label', '')})")
        elif named:
            report(f"{'eval':<9}[yellow]the models trained on {name} in the cache are of its earlier config (another "
                   f"scene, body force or horizon): baselines only; `crowdflow train --dataset {name}` trains one[/]")
        else:
            report(f"{'eval':<9}no model trained on {name} in the cache: baselines only")
        models = found[-1:]
    if ds.splits.by_video:
        role = {r: [g for g, f in zip(grids, ds.sources) if ds.splits.role_of(f) == r] for r in ("train", "val", "test")}
        if not role["test"]:
            raise BadInput(f"dataset {name} has no test file", "list one under [splits] test")
        report(f"{'eval':<9}{name}: fit on " + ", ".join(Path(f).name for f in ds.splits.train)
               + (", validate on " + ", ".join(Path(f).name for f in ds.splits.val) if ds.splits.val else "")
               + ", test on " + ", ".join(Path(f).name for f in ds.splits.test))
        flow = flow_of(store, role["test"][0]) if len(role["test"]) == 1 else None
        return EvalInputs(fields=role["test"], flow=flow, models=models, train_fields=role["train"],
                          val_fields=role["val"], label=name, dataset=name)
    fe = grids if len(grids) > 1 else grids[0]
    flow = flow_of(store, grids[0]) if len(grids) == 1 else None
    return EvalInputs(fields=fe, flow=flow, models=models, label=name, dataset=name)


def resolve_eval_inputs(store: Store, *, dataset: str | None, models: list[Path], fields: Path | None,
                        flow: Path | None, train_fields: Path | None, report) -> EvalInputs:
    """Pick what to evaluate from the options and the cache (see the module docstring)."""
    if dataset is not None and fields is not None:
        raise BadInput("--dataset and --fields both name what to evaluate on", "pass one of them")
    for p, opt in ((fields, "--fields"), (flow, "--flow"), (train_fields, "--train-fields"), *[(m, "--model")
                                                                                                 for m in models]):
        if p is not None:
            require_file(p, f"{opt} file", "check the path")
    seen: set[Path] = set()
    for m in models:  # the same model twice was rolled out and printed twice
        same = Path(m).resolve()
        if same in seen:
            raise BadInput(f"--model {m} is given twice", "give each model once")
        seen.add(same)
    if dataset is not None:  # the --model files given, if any: not the cache's latest model of the dataset
        got = _from_dataset(store, dataset, report, models=[Path(m) for m in models] if models else None)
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
