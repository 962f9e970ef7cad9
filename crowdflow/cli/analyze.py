"""`crowdflow analyze QUANTITY [FIELDS.nc]`: curl, divergence, speed, density, pressure or stress maps."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from crowdflow.cli.options import CacheDir, Force, output_path
from crowdflow.datasets import BODY_AREA_M2
from crowdflow.ui import say

ORDER = 60


def analyze_command(
    quantity: Annotated[str, typer.Argument(help="divergence | curl | speed | density | pressure | stress",
                                            show_default=False)],
    fields: Annotated[Optional[Path], typer.Argument(
        help="fields.nc or prediction.nc (default: the latest `grid` artifact of the cache, "
             "or `predict` with --prediction)", show_default=False)] = None,
    output: Annotated[Optional[Path], typer.Option("-o", "--output", help="Also copy analysis.nc, PNGs and MP4 "
                                                   "into this folder.", show_default=False,
                                                   parser=output_path)] = None,
    png: Annotated[bool, typer.Option("--png", help="A colour map per time step (PNG).")] = False,
    video: Annotated[bool, typer.Option("--video", help="An MP4 of the maps.")] = False,
    every: Annotated[int, typer.Option("--every", help="Draw the PNGs and MP4 of every Nth time step only "
                                       "(summary.png always uses every step).")] = 1,
    segment: Annotated[str, typer.Option("--segment", help="Fields' time per segment of maps, e.g. 60s: a killed "
                                         "run redraws only its last segment; a cluster draws each on a worker.")
                       ] = "60s",
    over: Annotated[Optional[Path], typer.Option("--over", help="Draw the maps over this source video "
                                                 "(implies --video unless --png is given).",
                                                 show_default=False)] = None,
    model: Annotated[Optional[Path], typer.Option("--model", help="model.pt whose rollout gives the stress.",
                                                  show_default=False)] = None,
    prediction: Annotated[bool, typer.Option("--prediction", help="Without FIELDS, take the latest `predict` "
                                             "artifact instead of `grid`.")] = False,
    radius: Annotated[Optional[float], typer.Option("--radius", help="Person radius in the fields' space "
                                                    "units (e.g. 20 px), for density from a crowd mask.",
                                                    show_default=False)] = None,
    px_per_m: Annotated[Optional[float], typer.Option("--px-per-m", help="Pixels per metre, for fields in px.",
                                                      show_default=False)] = None,
    density_threshold: Annotated[float, typer.Option("--density-threshold", help="Outline density above "
                                                     "this (persons m-2).")] = 5.0,
    pressure_threshold: Annotated[float, typer.Option("--pressure-threshold", help="Outline crowd pressure "
                                                      "above this (s-2; 0.02 = onset of crowd turbulence, "
                                                      "Helbing et al. 2007).")] = 0.02,
    pressure_radius: Annotated[float, typer.Option("--pressure-radius", help="R of the Gaussian "
                                                   "neighbourhood of the velocity variance (m).")] = 1.0,
    voronoi: Annotated[bool, typer.Option("--voronoi/--cells", help="Density from a crowd mask as PedPy's "
                                          "Voronoi density (each person's share reaches into the empty floor "
                                          "around it; grid the floor around the area), or the count per cell.")
                       ] = True,
    body_area: Annotated[float, typer.Option("--body-area", help="The plan area of one person's body (m^2), "
                                             "for density from the bodies extract marked.")] = BODY_AREA_M2,
    cache_dir: CacheDir = None,
    force: Force = False,
) -> None:
    """Maps of divergence, curl, speed, density, crowd pressure or stress: analysis.nc (+ PNG / MP4)."""
    from crowdflow.cache.store import default_store
    from crowdflow.stages import analyze as stage
    from crowdflow.stages import run

    params = stage.Params(quantity=quantity, png=png, video=video, every=every, segment=segment,
                          prediction=prediction, radius=radius,
                          px_per_m=px_per_m, density_threshold=density_threshold,
                          pressure_threshold=pressure_threshold, pressure_radius_m=pressure_radius, voronoi=voronoi,
                          body_area=body_area)
    result = run(stage.SPEC, {"fields": fields, "over": over, "model": model}, params,
                 store=default_store(cache_dir), force=force, out=output, report=say)
    stage.SPEC.show(result)

def register(app: typer.Typer) -> None:
    app.command("analyze")(analyze_command)
