"""Where crowdflow finds its configs and pipelines: built into the package, plus the user's folders.

Kinds and where a file of NAME lives:

    datasets   configs/datasets/NAME.toml     (crowdflow.datasets)
    models     configs/models/NAME.toml       (crowdflow.learn.variants)
    scenes     configs/scenes/NAME.toml       (crowdflow.sim.scene_file)
    pipelines  pipelines/NAME.toml            (crowdflow.pipeline, `crowdflow demo`)

The built-in files are the repository's top-level `configs/` and `pipelines/`, shipped inside the
package as `crowdflow.configs` and `crowdflow.pipelines` (see setup.py) and read through
`importlib.resources`, so a wheel and an editable install find the same files.

A user's folders add to them: each folder of `$CROWDFLOW_CONFIG_PATH` (separated by `os.pathsep`),
then `./configs` in the working directory, then the user config folder (`$CROWDFLOW_CONFIG_DIR`,
else `$XDG_CONFIG_HOME/crowdflow`, else `~/.config/crowdflow`; `%APPDATA%\\crowdflow` on Windows),
where `crowdflow datasets add` writes. A user folder is laid out like `configs/` (`datasets/`,
`models/`, `scenes/`, and `pipelines/` for pipelines). A user file overrides the built-in file of
the same kind and name; between user folders the first one listed wins.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from importlib import resources
from importlib.resources.abc import Traversable
from pathlib import Path

ENV_CONFIG_PATH = "CROWDFLOW_CONFIG_PATH"
ENV_CONFIG_DIR = "CROWDFLOW_CONFIG_DIR"
LOCAL_CONFIGS = "configs"
BUILTIN = "built-in"
CONFIG_KINDS = ("datasets", "models", "scenes")
PIPELINES = "pipelines"
KINDS = (*CONFIG_KINDS, PIPELINES)
SUFFIX = ".toml"


@dataclass(frozen=True)
class Resource:
    """One config or pipeline file.

    Attributes:
        kind: one of KINDS; name: the file's stem.
        path: the file (a `pathlib.Path` for every on-disk install; a Traversable in a zip).
        origin: `built-in`, or the user folder it came from.
    """

    kind: str
    name: str
    path: Traversable
    origin: str = BUILTIN

    @property
    def builtin(self) -> bool:
        return self.origin == BUILTIN

    def read_text(self) -> str:
        return self.path.read_text(encoding="utf-8")


def _check_kind(kind: str) -> None:
    if kind not in KINDS:
        raise ValueError(f"unknown resource kind {kind!r}; one of {', '.join(KINDS)}")


def builtin_folder(kind: str) -> Traversable:
    """The package's own folder of `kind`."""
    _check_kind(kind)
    if kind == PIPELINES:
        return resources.files("crowdflow.pipelines")
    return resources.files("crowdflow.configs") / kind


def _same(a: Path, b: Traversable) -> bool:
    return isinstance(b, Path) and a.resolve() == b.resolve()


def user_config_dir() -> Path:
    """The user config folder crowdflow writes to (`crowdflow datasets add`); it may not exist yet."""
    if os.environ.get(ENV_CONFIG_DIR, "").strip():
        return Path(os.environ[ENV_CONFIG_DIR]).expanduser()
    if os.environ.get("XDG_CONFIG_HOME", "").strip():
        return Path(os.environ["XDG_CONFIG_HOME"]).expanduser() / "crowdflow"
    if os.name == "nt" and os.environ.get("APPDATA"):
        return Path(os.environ["APPDATA"]) / "crowdflow"
    return Path.home() / ".config" / "crowdflow"


_WARNED: set[str] = set()  # config path entries already said to be no folder


def user_folders() -> list[Path]:
    """The user's config folders, highest precedence first: `$CROWDFLOW_CONFIG_PATH`, ./configs, then
    the user config folder (`user_config_dir`).

    Folders that do not exist are left out, and so is ./configs where it is the built-in folder
    itself (the working directory is the repository of an editable install)."""
    raw = [p for p in os.environ.get(ENV_CONFIG_PATH, "").split(os.pathsep) if p.strip()]
    for p in raw:  # a mistyped entry was left out without a word
        if not Path(p).expanduser().is_dir() and p not in _WARNED:
            from crowdflow.ui import warn

            _WARNED.add(p)
            warn(f"{ENV_CONFIG_PATH} entry {p} is not a folder: its configs are not read (fix or unset it)")
    candidates = [Path(p).expanduser() for p in raw] + [Path.cwd() / LOCAL_CONFIGS, user_config_dir()]
    builtin = resources.files("crowdflow.configs")
    out: list[Path] = []
    for folder in candidates:
        if not folder.is_dir() or _same(folder, builtin) or any(folder.resolve() == o.resolve() for o in out):
            continue
        out.append(folder)
    return out


def _files(folder: Traversable) -> list[Traversable]:
    if not folder.is_dir():
        return []
    return [f for f in folder.iterdir() if f.is_file() and f.name.endswith(SUFFIX)]


def entries(kind: str) -> dict[str, Resource]:
    """Every file of `kind` by name, sorted: the built-in ones with the user folders laid over them."""
    _check_kind(kind)
    found = {f.name[: -len(SUFFIX)]: Resource(kind, f.name[: -len(SUFFIX)], f) for f in _files(builtin_folder(kind))}
    for folder in reversed(user_folders()):  # lowest precedence first, so the first folder wins
        for f in _files(folder / kind):
            name = f.name[: -len(SUFFIX)]
            found[name] = Resource(kind, name, f, origin=str(folder))
    return dict(sorted(found.items()))


def names(kind: str) -> list[str]:
    """The names of every file of `kind`, sorted."""
    return list(entries(kind))


def find(kind: str, name: str) -> Resource | None:
    """The file of `kind` called `name` (a user's first), or None."""
    return entries(kind).get(name)


def describe_folders() -> str:
    """One line: where configs are read from, in order of precedence."""
    builtin = Path(str(builtin_folder("datasets"))).parent
    user = [str(f) for f in user_folders()]
    mine = f"yours in {', '.join(user)} over " if user else ""
    return (f"configs: {mine}the built-in ones in {builtin}; a file of yours (./configs/KIND/NAME.toml, "
            f"${ENV_CONFIG_PATH} or {user_config_dir()}) adds to them or overrides the built-in one of that name")


def builtin_names(kind: str) -> list[str]:
    """The names of the package's own files of `kind`, sorted."""
    return sorted(f.name[: -len(SUFFIX)] for f in _files(builtin_folder(kind)))


def package_data(name: str) -> Traversable:
    """A file shipped in `crowdflow/data`."""
    return resources.files("crowdflow") / "data" / name


def checkout_root() -> Path | None:
    """The source checkout crowdflow runs from (an editable install), or None for an installed wheel."""
    root = Path(str(resources.files("crowdflow"))).resolve().parent
    return root if (root / "pyproject.toml").is_file() and (root / LOCAL_CONFIGS).is_dir() else None
