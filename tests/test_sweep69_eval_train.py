"""Bad inputs of `eval` and `train` a sweep found running with exit 0 (or refused late): one clear line, in a
pipeline as on the command line (the promise of tests/test_bad_inputs.py)."""

from __future__ import annotations

from pathlib import Path

import pytest
from typer.testing import CliRunner

from tests.test_bad_inputs import _fields, run_case

runner = CliRunner()
EVAL = ["--horizon", "0.5s", "--trials", "1", "--stride", "5", "--danger", "none"]


@pytest.fixture(scope="module")
def files(tmp_path_factory) -> dict[str, Path]:
    d = tmp_path_factory.mktemp("files")
    return {"dir": d, "fields": _fields(d / "f.nc")}


def _says(res, text: str) -> None:
    assert text in res.output, res.output


def _pipeline(tmp_path: Path, body: str) -> Path:
    p = tmp_path / "p.toml"
    p.write_text(body)
    return p


def test_a_pipelines_eval_refuses_a_dataset_beside_its_fields(tmp_path, files):
    """The CLI refuses --dataset with --fields; a pipeline mixed the demo's scale and walls into the file's eval."""
    p = _pipeline(tmp_path, f'[[stage]]\nname = "eval"\nfields = "{files["fields"]}"\ndataset = "demo"\n'
                            'baselines = "persistence"\ntrials = 1\nstride = 5\nhorizon = "0.5s"\ndanger = "none"\n')
    _says(run_case(tmp_path, ["run", str(p)], out=False), 'dataset = "demo" and fields = "f.nc" both name what')
