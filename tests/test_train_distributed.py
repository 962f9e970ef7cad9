"""`crowdflow train` under torchrun: 2 gloo ranks give the single process's model; rank 0 alone writes."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from crowdflow.cache import Store
from crowdflow.io.fields import write_fields
from crowdflow.learn.distributed import Ranks
from tests.test_train import drifting_blob

ARGS = ["train", "--fields", "f.nc", "--model", "crowd", "--epochs", "1", "--radius", "0.3", "--clip", "0.3s",
        "--clips-per-epoch", "8", "--lr", "0.01"]


def test_a_batch_is_dealt_over_the_ranks():
    ranks = [Ranks(rank=r, world=3) for r in range(3)]
    assert [r.mine(4) for r in ranks] == [[0, 3], [1], [2]]
    assert sorted(k for r in ranks for k in r.mine(4)) == [0, 1, 2, 3]  # the union is the one batch
    assert Ranks().mine(4) == [0, 1, 2, 3] and Ranks().writer and not ranks[1].writer


def _grads_on_rank(rank: int, world: int, port: int, out: str) -> None:
    """Rank `rank` of a gloo group: its share of a batch of 5 losses, the batch's gradient all-reduced."""
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port), WORLD_SIZE=str(world), RANK=str(rank))
    import crowdflow.learn.distributed as dist

    ranks = dist.init("cpu")
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 1)
    ranks.sync(model)
    x = torch.arange(15.0).reshape(5, 3) / 10
    mine = ranks.mine(5)
    total = sum((model(x[k]) ** 2).sum() for k in mine) if mine else torch.zeros(())
    loss, count, stepped = ranks.backward(model, total, len(mine))
    torch.save({"grad": [p.grad for p in model.parameters()], "loss": loss, "count": count,
                "stepped": stepped, "mine": mine}, f"{out}.{rank}")
    torch.distributed.destroy_process_group()


@pytest.mark.slow
def test_gradients_of_the_ranks_shares_are_the_whole_batchs(tmp_path):
    import socket

    import torch.multiprocessing as mp

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    mp.spawn(_grads_on_rank, args=(2, port, str(tmp_path / "r")), nprocs=2, join=True)
    torch.manual_seed(0)
    model = torch.nn.Linear(3, 1)
    x = torch.arange(15.0).reshape(5, 3) / 10
    total = sum((model(x[k]) ** 2).sum() for k in range(5))
    loss, count, _ = Ranks().backward(model, total, 5)
    for r in range(2):
        got = torch.load(tmp_path / f"r.{r}")
        assert got["mine"] == [[0, 2, 4], [1, 3]][r] and got["count"] == count == 5 and got["stepped"]
        assert got["loss"] == pytest.approx(loss, rel=1e-6)
        for g, p in zip(got["grad"], model.parameters()):
            assert torch.allclose(g, p.grad, rtol=1e-6)  # the mean over the batch, not over a share


def _train(folder: Path, ranks: int) -> subprocess.CompletedProcess:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "CROWDFLOW_CACHE": str(folder / "cache")}
    cli = [sys.executable, "-m", "crowdflow.cli.main"]
    if ranks > 1:
        cli = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc-per-node={ranks}",
               "-m", "crowdflow.cli.main"]
    return subprocess.run(cli + ARGS + ["-o", "model.pt"], cwd=folder, env=env, capture_output=True, text=True,
                          timeout=600)


@pytest.mark.slow
def test_two_gloo_ranks_train_the_single_process_model(tmp_path):
    runs = {}
    for n in (1, 2):
        folder = tmp_path / f"ranks{n}"
        folder.mkdir()
        write_fields(drifting_blob(30), folder / "f.nc")
        out = _train(folder, n)
        assert out.returncode == 0, out.stderr[-3000:]
        entries = Store(folder / "cache").entries("train")
        assert len(entries) == 1  # rank 0 wrote the one entry; the other rank wrote nothing there
        runs[n] = (torch.load(folder / "model.pt", weights_only=False), entries[0], out.stdout)
    (one, e1, _), (two, e2, stdout) = runs[1], runs[2]
    assert e1.key == e2.key  # the same stage run, however many processes ran it
    assert stdout.count("computed") == 1  # one rank's status lines
    w1, w2 = one["weights"], two["weights"]
    assert set(w1) == set(w2)
    for k in w1:
        assert torch.allclose(w1[k], w2[k], rtol=1e-4, atol=1e-6), k
    h1, h2 = one["history"][0], two["history"][0]
    assert h2["train_loss"] == pytest.approx(h1["train_loss"], rel=1e-5)
    assert h2["val_loss"] == pytest.approx(h1["val_loss"], rel=1e-4)


def test_a_clip_alone_has_its_loss_in_a_batch():
    """People entering during a clip see that clip's own grid mass in a call of one clip as in a batch
    (a share of a batch on one rank may be a call of one clip)."""
    from crowdflow.learn.batch import Item, batch_errors
    from crowdflow.learn.data import clips_of, series_from_fields, velocity_scale
    from crowdflow.learn.model import CrowdMPM, DataScales
    from crowdflow.learn.train import TrainOptions, clip_seed, entries_of, scene_for, start_people
    from crowdflow.learn.variants import load_variant

    torch.set_num_threads(1)
    tr = series_from_fields(drifting_blob(30).isel(time=slice(0, 18)), label="train")
    opts = TrainOptions(radius=0.3, clip_s=0.3)
    torch.manual_seed(0)
    model = CrowdMPM(load_variant("crowd"), DataScales(radius=0.3, velocity_scale=velocity_scale([tr]),
                                                       frame_dt=tr.frame_dt))
    with torch.no_grad():
        for p in model.parameters():
            p.add_(0.05 * torch.randn_like(p))
    scene = scene_for(tr)
    items = [Item(tr, c, start_people(model, tr, scene, c.start, opts=opts, seed=clip_seed(0, 0, k)),
                  entries_of(tr, c, opts=opts, seed=clip_seed(0, 0, k))) for k, c in enumerate(clips_of([tr], 3)[:3])]
    with torch.no_grad():
        whole = batch_errors(model, items, [scene] * 3, residual=False)
        alone = [batch_errors(model, [it], [scene], residual=False)[0] for it in items]
    for a, w in zip(alone, whole):
        assert torch.allclose(a, w, atol=1e-7)
