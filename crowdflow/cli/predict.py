"""`crowdflow predict`: roll a trained model out from the frames observed up to a start."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from crowdflow.ui import say
from crowdflow.cli.options import CacheDir, Force, Output

ORDER = 40


def register(app: typer.Typer) -> None:
    @app.command("predict")
    def predict_cmd(
        model: Annotated[Optional[Path], typer.Option("--model", help="model.pt (default: the latest trained).")] = None,
        fields: Annotated[Optional[Path], typer.Option("--fields", help="fields.nc holding the start frame "
                                                       "(default: the latest grid).")] = None,
        start: Annotated[str, typer.Option("--start", help="Time of the observed start frame (e.g. 4s).")] = "0",
        horizon: Annotated[Optional[str], typer.Option("--horizon", help="Predict every frame interval up to this "
                                                       "\\[default: 2s].", show_default=False)] = None,
        times: Annotated[Optional[str], typer.Option("--times", help="Exact times after the start instead, "
                                                     "e.g. 0.5s,1s,2s.")] = None,
        trials: Annotated[int, typer.Option("--trials", help="Stochastic trials (mean and spread written).")] = 10,
        flow: Annotated[bool, typer.Option("--flow", help="Also write the predicted per-pixel flow (G2P).")] = False,
        seed: Annotated[int, typer.Option("--seed", help="Random seed.")] = 0,
        alarm: Annotated[Optional[float], typer.Option(
            "--alarm", help="Also write alarm.nc / alarm.png: the cells whose predicted density exceeds this "
                            "many persons per m^2, per predicted time.", show_default=False)] = None,
        scene: Annotated[Optional[str], typer.Option(
            "--scene", help="The fields' own scene: a dataset's name, a .wkt file of the scene in metres, or none "
                            "(no walls) \\[default: the scene the model was trained in].", show_default=False)] = None,
        cache_dir: CacheDir = None,
        force: Force = False,
        output: Output = None,
    ) -> None:
        """Predict u, v, mass at any times from the frames observed up to the start; trajectories of the people too."""
        from crowdflow.cache import default_store
        from crowdflow.stages import predict as stage
        from crowdflow.stages import run

        params = stage.Params(start=start, horizon=horizon, times=times, trials=trials, seed=seed, flow=flow,
                              alarm=alarm)
        from crowdflow.analysis.danger import ALARM_FILE, ALARM_PNG
        from crowdflow.cache.stage import beside

        # beside -o PRED.nc: PRED.trajectories.csv, ..., checked before computing and placed with it; those an
        # earlier predict placed there and this run does not write are removed
        written = {stage.TRAJECTORIES_FILE: True, stage.FLOW_FILE: flow, ALARM_FILE: alarm is not None,
                   ALARM_PNG: alarm is not None}
        result = run(stage.SPEC, {"model": model, "fields": fields, "scene": scene}, params,
                     store=default_store(cache_dir), force=force, out=output, report=say,
                     beside=written if output is not None else None)
        for name in (n for n, on in written.items() if on and (output is not None or n in (ALARM_FILE, ALARM_PNG))):
            say(f"{'':<9}-> {beside(output, name) if output is not None else result.entry.path / name}")
