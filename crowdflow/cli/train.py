"""`crowdflow train`: learn a CrowdMPM variant from fields (or a dataset's videos)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from crowdflow.cli.options import CacheDir, Force, Output

ORDER = 30


def register(app: typer.Typer) -> None:
    @app.command("train")
    def train_cmd(
        fields: Annotated[Optional[list[Path]], typer.Option("--fields", help="fields.nc to train on (repeatable); "
                                                             "each is split 60/20/20 % in time.")] = None,
        dataset: Annotated[Optional[str], typer.Option("--dataset", help="Train on a dataset's gridded videos.")] = None,
        model: Annotated[Optional[str], typer.Option("--model", help="Variant: fluid, fluid-learned, crowd, "
                                                     "crowd-active, full, or a .toml \\[default: full].",
                                                     show_default=False)] = None,
        epochs: Annotated[int, typer.Option("--epochs", help="Most epochs (training stops earlier once the "
                                            "validation loss stops improving, see --patience).")] = 100,
        patience: Annotated[int, typer.Option("--patience", help="Epochs without a better validation loss "
                                              "before a stage ends (the last stage: training stops).")] = 8,
        time_budget: Annotated[Optional[str], typer.Option("--time-budget", help="Wall time of the whole "
                                                           "training, the output map's fit included (e.g. 15min): "
                                                           "the epochs stop within their share of it.")] = None,
        clip: Annotated[Optional[str], typer.Option("--clip", help="Training clip length (e.g. 2s); "
                                                    "default: the variant's.")] = None,
        radius: Annotated[Optional[float], typer.Option("--radius", help="Particle radius in the fields' space "
                                                        "units (default: the dataset's, or 0.2 m).")] = None,
        drop_frames: Annotated[float, typer.Option("--drop-frames", help="Share of training frames removed at "
                                                   "random (missing frames drop out of the loss).")] = 0.0,
        lr: Annotated[Optional[float], typer.Option("--lr", help="Adam learning rate (default: the variant's, "
                                                    "3e-3).")] = None,
        clips_per_epoch: Annotated[Optional[int], typer.Option("--clips-per-epoch", help="Clips per epoch.")] = None,
        device: Annotated[str, typer.Option("--device", help="cpu or cuda.")] = "cpu",
        seed: Annotated[int, typer.Option("--seed", help="Random seed (same seed, same model).")] = 0,
        resume: Annotated[Optional[Path], typer.Option("--resume", help="Continue training this model.pt.")] = None,
        select: Annotated[bool, typer.Option("--select", help="Train the whole ladder (fluid .. full) and keep the "
                                             "simplest variant within 2 % of the best validation Errvel.")] = False,
        correction: Annotated[bool, typer.Option("--correction/--no-correction", help="Fit on the validation "
                                                 "frames how far forecasts carry the start's innovation (the "
                                                 "observed frame minus the model's one-frame forecast).")] = True,
        closure: Annotated[bool, typer.Option("--closure/--no-closure", help="With the correction, also fit a "
                                              "closure network on rollouts from the training fields; held-out "
                                              "validation starts decide which the model keeps.")] = True,
        cache_dir: CacheDir = None,
        force: Force = False,
        output: Output = None,
    ) -> None:
        """Train CrowdMPM: MSE on grid velocities over observed frames, staged, best checkpoint kept."""
        from crowdflow.cache import default_store
        from crowdflow.cli._train_support import check_select, train_from_cli
        from crowdflow.stages import train as stage

        check_select(select, model=model, resume=resume)
        params = stage.Params(model="full" if model is None else model, epochs=epochs, seed=seed, radius=radius, clip=clip,
                              drop_frames=drop_frames,
                              lr=lr, clips_per_epoch=clips_per_epoch, dataset=dataset or "", device=device,
                              patience=patience, time_budget=time_budget, correction=correction,
                              closure=closure)
        from crowdflow.learn.distributed import for_this_rank

        store, output = for_this_rank(default_store(cache_dir), output, device)  # torchrun: rank 0 writes
        train_from_cli(fields=fields or [], dataset=dataset, params=params, resume=resume,
                       store=store, force=force, output=output, select=select)
