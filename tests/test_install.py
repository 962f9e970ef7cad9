"""Configs and pipelines are found the same way in a wheel and in an editable install, and a
user's folders add to them and override them (crowdflow.resources)."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest
from typer.testing import CliRunner

from crowdflow import resources
from crowdflow.cli.main import app
from crowdflow.datasets import load_dataset
from crowdflow.errors import BadInput
from crowdflow.learn.variants import available_variants, load_variant
from crowdflow.pipeline import load_pipeline, pipeline_path
from crowdflow.sim.scene_file import load_scene, scene_names

REPO = Path(__file__).resolve().parents[1]
runner = CliRunner()


@pytest.fixture
def elsewhere(tmp_path, monkeypatch):
    """Run in an empty folder outside the checkout, with no user config path set."""
    work = tmp_path / "work"
    work.mkdir()
    monkeypatch.chdir(work)
    monkeypatch.delenv(resources.ENV_CONFIG_PATH, raising=False)
    return work


def _write(folder: Path, kind: str, name: str, text: str) -> Path:
    path = folder / kind / f"{name}.toml"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(text)
    return path


def test_every_kind_has_its_built_in_files_from_the_package(elsewhere):
    assert {"demo", "drill1", "hajj"} <= set(resources.names("datasets"))
    assert resources.names("models") == ["crowd", "crowd-active", "fluid", "fluid-learned", "full"]
    assert {"evacuation", "bottleneck"} <= set(resources.names("scenes"))
    assert "demo" in resources.names("pipelines")
    entry = resources.find("scenes", "evacuation")
    assert entry.builtin and entry.read_text().startswith(("name", "#", "description"))
    assert resources.user_folders() == []
    with pytest.raises(ValueError):
        resources.names("colours")


def test_the_built_in_files_are_the_top_level_configs_of_this_checkout(elsewhere):
    # an editable install maps crowdflow.configs onto configs/: edits there are seen at once
    assert Path(str(resources.builtin_folder("models"))).resolve() == (REPO / "configs" / "models").resolve()
    assert Path(str(resources.builtin_folder("pipelines"))).resolve() == (REPO / "pipelines").resolve()
    assert resources.checkout_root() == REPO.resolve()


def test_a_working_directory_configs_folder_adds_and_overrides(elsewhere):
    demo = (REPO / "configs" / "datasets" / "demo.toml").read_text()
    _write(elsewhere / "configs", "datasets", "mine", demo.replace("horizon = 2.0", "horizon = 3.0"))
    _write(elsewhere / "configs", "datasets", "demo", demo.replace("horizon = 2.0", "horizon = 1.5"))
    assert "mine" in resources.names("datasets")
    mine, own_demo = load_dataset("mine"), load_dataset("demo")
    assert mine.horizon == 3.0 and own_demo.horizon == 1.5
    assert own_demo.origin == str(elsewhere / "configs") and load_dataset("hajj").origin == resources.BUILTIN


def test_the_config_path_wins_over_the_working_directory_and_lists_folders_in_order(elsewhere, tmp_path,
                                                                                      monkeypatch):
    full = (REPO / "configs" / "models" / "full.toml").read_text()
    first, second = tmp_path / "first", tmp_path / "second"
    own = lambda text: "\n".join(f'description = "{text}"' if line.startswith("description") else line  # noqa: E731
                                  for line in full.splitlines())
    _write(first, "models", "full", own("first"))
    _write(second, "models", "full", own("second"))
    _write(second, "models", "tiny", full)
    _write(elsewhere / "configs", "models", "full", own("cwd"))
    monkeypatch.setenv(resources.ENV_CONFIG_PATH, os.pathsep.join([str(first), str(second), str(tmp_path / "no")]))
    assert resources.user_folders() == [first, second, elsewhere / "configs"]
    assert load_variant("full").description == "first"
    assert "tiny" in available_variants()
    assert resources.find("models", "full").origin == str(first)
    line = resources.describe_folders()
    assert line.index(str(first)) < line.index(str(second)) < line.index("built-in")


def test_user_scenes_and_pipelines_are_found_by_name(elsewhere):
    scene = (REPO / "configs" / "scenes" / "bottleneck.toml").read_text()
    _write(elsewhere / "configs", "scenes", "my-hall", scene)
    _write(elsewhere / "configs", "pipelines", "short", '[[stage]]\nname = "synth"\nscene = "demo"\n')
    assert "my-hall" in scene_names() and load_scene("my-hall").dx > 0
    assert pipeline_path("short").parent == elsewhere / "configs" / "pipelines"
    assert load_pipeline(Path("short")) == [("synth", {"scene": "demo"})]
    assert pipeline_path("demo").resolve() == (REPO / "pipelines" / "demo.toml").resolve()


def test_a_broken_user_file_and_unknown_names_are_one_line_errors(elsewhere):
    _write(elsewhere / "configs", "datasets", "broken", "kind = = 1\n")
    with pytest.raises(BadInput, match="broken.toml is not valid TOML"):
        load_dataset("broken")
    with pytest.raises(BadInput, match="pipeline file not found: nowhere; pass a pipeline .toml or one of: demo"):
        pipeline_path("nowhere")
    res = runner.invoke(app, ["train", "--model", "nope"])
    assert res.exit_code == 2 and "unknown model variant 'nope'" in res.output


def test_datasets_command_says_which_entries_are_the_users(elsewhere):
    demo = (REPO / "configs" / "datasets" / "demo.toml").read_text()
    _write(elsewhere / "configs", "datasets", "mine", demo)
    res = runner.invoke(app, ["datasets"], terminal_width=400)
    assert res.exit_code == 0, res.output
    rows = {line.split("│")[1].strip(): line for line in res.output.splitlines() if line.count("│") > 5}
    assert rows["mine"].split("│")[-2].strip() == "configs" and rows["hajj"].split("│")[-2].strip() == "built-in"
    assert "yours in " + str(elsewhere / "configs") in " ".join(res.output.split())


# --- the wheel ------------------------------------------------------------------------------------

def _site_packages(venv: Path) -> Path:
    rel = Path(sysconfig.get_path("purelib")).relative_to(sysconfig.get_path("data"))
    return venv / rel


def test_the_wheel_installed_outside_the_checkout_lists_datasets_and_simulates(tmp_path):
    # built from a clean copy of the sources: no stale build/ folder, nothing written into the checkout
    src, dist = tmp_path / "src", tmp_path / "dist"
    shutil.copytree(REPO, src, ignore=shutil.ignore_patterns(".git", ".venv", "build", "*.egg-info", ".crowdflow",
                                                             "__pycache__", ".pytest_cache", ".hypothesis", "out"))
    subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation", "-w",
                    str(dist), str(src)], check=True, capture_output=True, text=True, timeout=600)
    (wheel,) = dist.glob("crowdflow-*.whl")
    names = zipfile.ZipFile(wheel).namelist()
    assert "crowdflow/configs/models/full.toml" in names and "crowdflow/pipelines/demo.toml" in names
    assert "crowdflow/configs/scenes/evacuation.toml" in names and "crowdflow/data/demo_bottleneck.wkt" in names
    # a fresh venv holding only the wheel; its dependencies are read from this test's venv (a plain path,
    # so this venv's editable crowdflow is not seen), which saves the download of torch
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=300)
    subprocess.run([sys.executable, "-m", "pip", "--python", str(venv / "bin" / "python"), "install", "-q",
                    "--no-deps", str(wheel)], check=True, capture_output=True, text=True, timeout=600)
    (_site_packages(venv) / "deps.pth").write_text(sysconfig.get_path("purelib") + "\n")
    work = tmp_path / "work"
    work.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", resources.ENV_CONFIG_PATH)}
    env.update(CROWDFLOW_CACHE=str(work / "cache"), COLUMNS="200", OMP_NUM_THREADS="1")
    run = lambda *args: subprocess.run([str(venv / "bin" / "crowdflow"), *args], cwd=work, env=env,  # noqa: E731
                                       capture_output=True, text=True, timeout=600)
    where = subprocess.run([str(venv / "bin" / "python"), "-c", "import crowdflow; print(crowdflow.__file__)"],
                           cwd=work, env=env, capture_output=True, text=True, check=True).stdout
    assert Path(where).resolve().is_relative_to(venv.resolve()), where
    listed = run("datasets")
    assert listed.returncode == 0, listed.stderr
    for name in ("demo", "drill1", "hajj", "bottleneck"):
        assert f"│ {name} " in listed.stdout, listed.stdout
    assert str(venv) in " ".join(listed.stdout.split())  # the built-in configs come from the wheel
    sim = run("simulate", "--scene", "evacuation", "--duration", "1s", "--no-video")
    assert sim.returncode == 0, sim.stdout[-2000:] + sim.stderr[-2000:]
    assert "evacuation" in sim.stdout and "engine steps" in sim.stdout
