"""Fixture data -> windows -> training (loss goes down) -> checkpoint -> resume -> DDP."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest
import torch

from diffgrasp_core.checkpoint import CheckpointError, load_model, save_model
from diffgrasp_core.data.clips import Clip, DataError, read_dataset, resample_clip
from diffgrasp_core.data.dataset import WindowDataset
from diffgrasp_core.data.fixture import write_fixture_dataset
from diffgrasp_core.representation import MOTION_DIM, split_object_condition, unpack_motion
from diffgrasp_core.train import TrainConfig, TrainError, train

from .conftest import REPO


@pytest.fixture(scope="module")
def fixture_dir(tmp_path_factory):
    return write_fixture_dataset(tmp_path_factory.mktemp("fixture"), n_clips=4, frames=48)


@pytest.fixture(scope="module")
def dataset(fixture_dir, tmp_path_factory):
    return WindowDataset(fixture_dir, "train", stride=6, cache_dir=tmp_path_factory.mktemp("cache"))


def test_fixture_holds_the_object_without_sliding(dataset):
    from diffgrasp_core.rotations import axis_angle_to_matrix

    for c in dataset.clips:
        assert c.contact[:, 1].all() and not c.contact[:, 0].any()  # right hand holds, left hangs
        g = dataset.objects[c.object_id]
        rm = axis_angle_to_matrix(torch.as_tensor(c.poses))
        with torch.no_grad():
            v = dataset.body(rm, torch.as_tensor(c.betas)[None], torch.as_tensor(c.transl), vertices="right_hand").vertices.numpy()
        local = np.einsum("tji,tvj->tvi", c.obj_rot, v - c.obj_transl[:, None])
        d = g.exact_sdf(local.reshape(-1, 3)).reshape(local.shape[:2]).min(1)
        assert np.all((d > 0.0005) & (d < 0.01)) and np.ptp(d) < 1e-4  # a constant gap under 1 cm, no penetration
        assert np.abs(local - local[:1]).max() < 1e-4  # the hand does not move on the object


def test_windows_shapes_and_canonical_frame(dataset):
    assert len(dataset) == 3 * 4  # 48 frames, window 30, stride 6
    it = dataset[1]
    shapes = {"motion": (30, MOTION_DIM), "obj": (30, 12), "bps": (30, 1024, 3), "ident": (13,),
              "contact": (30, 2), "betas": (10,), "joints": (30, 55, 3), "object_index": ()}
    for k, s in shapes.items():
        assert tuple(it[k].shape) == s and it[k].dtype in (torch.float32, torch.int64), k
    pelvis = it["joints"][0, 0]
    assert abs(float(pelvis[0])) < 1e-5 and abs(float(pelvis[1])) < 1e-5  # first pelvis at x = y = 0
    u = unpack_motion(it["motion"])
    assert float(u["rotmats"][0, 0][:, 2] @ torch.tensor([0.0, -1.0, 0.0])) > 0.999  # facing -y
    # kappa is the wrist relative to the object centroid
    assert torch.allclose(u["kappa"][:, 1], it["joints"][:, 21] - it["obj"][:, 0:3], atol=1e-5)
    # BPS: offsets land on the object's surface
    o = split_object_condition(it["obj"])
    geom = dataset.objects[dataset.object_ids[int(it["object_index"])]]
    pts = o["centroid"][0] + torch.as_tensor(dataset.basis[:50]) + it["bps"][0, :50]
    local = (pts - o["transl"][0]) @ o["rotmats"][0]
    assert np.abs(geom.exact_sdf(local.numpy())).max() < 0.01


def test_data_errors(tmp_path, fixture_dir):
    with pytest.raises(DataError, match="does not exist"):
        read_dataset(tmp_path / "none")
    tmp_path.joinpath("objects.json").write_text('{"objects": {}}')
    with pytest.raises(DataError, match="no clips"):
        read_dataset(tmp_path)
    with pytest.raises(DataError, match="no split 'test'"):
        WindowDataset(fixture_dir, "test")
    bad = tmp_path / "bad.npz"
    np.savez(bad, transl=np.zeros((3, 3)))
    with pytest.raises(DataError, match="clip misses"):
        Clip.load(bad)


def test_resample_clip(fixture_dir):
    c = Clip.load(next((fixture_dir / "clips").glob("*.npz")))
    up = resample_clip(c, 30.0)
    assert up.frames == 2 * c.frames - 1
    assert np.allclose(up.transl[::2], c.transl, atol=1e-6) and np.allclose(up.obj_rot[::2], c.obj_rot, atol=1e-5)
    back = resample_clip(up, 15.0)
    assert np.allclose(back.poses, c.poses, atol=1e-4)


def _cfg(fixture_dir, out, **kw):
    base = dict(data=str(fixture_dir), out=str(out), preset="tiny", steps=150, batch=4, workers=0, log_every=25,
                ckpt_every=75, val_every=75, stride=6, stats_windows=50, lr=1e-3)
    base.update(kw)
    return TrainConfig(**base)


def test_training_reduces_the_loss_and_saves_a_loadable_model(fixture_dir, tmp_path):
    out = train(_cfg(fixture_dir, tmp_path / "run"), progress=lambda *a: None)
    log = [json.loads(l) for l in (out / "train_log.jsonl").read_text().splitlines()]
    assert log[-1]["step"] == 150
    assert log[-1]["total"] < 0.6 * log[0]["total"], (log[0]["total"], log[-1]["total"])
    m = load_model(out)
    assert m.net.cfg.d_model == 64 and m.basis.shape == (1024, 3)
    # save -> load -> identical outputs
    save_model(tmp_path / "copy", m.net, m.stats, m.basis, m.config)
    m2 = load_model(tmp_path / "copy")
    args = (torch.randn(2, 30, MOTION_DIM), torch.tensor([3, 900]), torch.randn(2, 30, 12), torch.randn(2, 30, 1024, 3), torch.randn(2, 13))
    with torch.no_grad():
        assert torch.equal(m.net(*args), m2.net(*args))
    # resume: the same command with more steps continues from the checkpoint
    out = train(_cfg(fixture_dir, tmp_path / "run", steps=175), progress=lambda *a: None)
    log = [json.loads(l) for l in (out / "train_log.jsonl").read_text().splitlines()]
    assert log[-1]["step"] == 175 and json.loads((out / "checkpoint" / "state.json").read_text())["step"] == 175
    with pytest.raises(TrainError, match="other settings"):
        train(_cfg(fixture_dir, tmp_path / "run", lr=5e-4), progress=lambda *a: None)
    # --init: a new run continues a released model (its weights, stats and step count)
    msgs = []
    out2 = train(_cfg(fixture_dir, tmp_path / "cont", steps=180, init=str(out)), progress=msgs.append)
    assert any("started from the model" in m and "175 steps" in m for m in msgs), msgs
    log2 = [json.loads(l) for l in (out2 / "train_log.jsonl").read_text().splitlines()]
    assert log2[0]["step"] > 175 and log2[-1]["step"] == 180
    assert log2[0]["total"] < 0.5 * log[0]["total"]  # starts where the first run was, not from scratch
    assert torch.equal(load_model(out2).stats.motion_mean, load_model(out).stats.motion_mean)
    with pytest.raises(TrainError, match="other settings than preset"):
        train(_cfg(fixture_dir, tmp_path / "cont2", steps=180, init=str(out), preset="small"), progress=lambda *a: None)


def test_released_weights_are_the_moving_average(fixture_dir, tmp_path):
    from safetensors.torch import load_file

    out = train(_cfg(fixture_dir, tmp_path / "run", steps=20, log_every=10, ckpt_every=10, val_every=10),
                progress=lambda *a: None)
    ck = out / "checkpoint"
    raw, ema = load_file(str(ck / "model.safetensors")), load_file(str(ck / "ema.safetensors"))
    rel = load_model(out).net.state_dict()
    assert json.loads((ck / "state.json").read_text())["ema_updates"] == 20
    key = next(k for k in raw if raw[k].dtype.is_floating_point and raw[k].numel() > 100)
    assert not torch.allclose(raw[key], ema[key])  # the average lags the weights
    assert all(torch.equal(rel[k], ema[k]) for k in ema)  # and it is what is released
    # resumed: the average goes on from where it was
    out = train(_cfg(fixture_dir, tmp_path / "run", steps=30, log_every=10, ckpt_every=10, val_every=10),
                progress=lambda *a: None)
    assert json.loads((ck / "state.json").read_text())["ema_updates"] == 30
    # switched off: no average, the weights themselves are released
    out = train(_cfg(fixture_dir, tmp_path / "plain", steps=10, log_every=10, ckpt_every=10, val_every=10, ema=0.0),
                progress=lambda *a: None)
    assert not (out / "checkpoint" / "ema.safetensors").exists()
    raw = load_file(str(out / "checkpoint" / "model.safetensors"))
    assert all(torch.equal(load_model(out).net.state_dict()[k], raw[k]) for k in raw)


def test_checkpoint_errors(tmp_path, fixture_dir):
    with pytest.raises(CheckpointError, match="no config.json"):
        load_model(tmp_path)
    out = train(_cfg(fixture_dir, tmp_path / "r", steps=2, log_every=1, ckpt_every=2, val_every=2), progress=lambda *a: None)
    cfg = json.loads((out / "config.json").read_text())
    cfg["network"]["d_model"] = 32
    (out / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="does not match its config"):
        load_model(out)
    cfg["network"]["wings"] = 2
    (out / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match="unknown network config"):
        load_model(out)


def test_ddp_two_gloo_processes(fixture_dir, tmp_path):
    env = dict(os.environ, OMP_NUM_THREADS="1")
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc_per_node", "2",
           "-m", "diffgrasp_core", "train", "--data", str(fixture_dir), "--config", "tiny", "--out", str(tmp_path / "ddp"),
           "--steps", "3", "--batch", "2", "--workers", "0", "--log-every", "1", "--ckpt-every", "3", "--val-every", "3"]
    r = subprocess.run(cmd, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    assert "world size 2" in r.stdout
    log = [json.loads(l) for l in (tmp_path / "ddp" / "train_log.jsonl").read_text().splitlines()]
    assert [l["step"] for l in log] == [1, 2, 3]
    load_model(tmp_path / "ddp")


def test_bps_cache_gives_the_same_windows(fixture_dir, tmp_path):
    a = WindowDataset(fixture_dir, "train", stride=6, cache_dir=tmp_path)
    b = WindowDataset(fixture_dir, "train", stride=6, cache_dir=tmp_path, bps_cache=True)
    for i in (0, 5):
        first, again = b[i]["bps"], b[i]["bps"]  # computed, then read from the cache
        assert torch.allclose(first, a[i]["bps"], atol=1e-3) and torch.allclose(again, first, atol=1e-3)
    assert len(list((tmp_path / "bps").rglob("*.npy"))) == 2


def test_widen_stats_keeps_the_models_features_and_widens_a_still_one():
    """An --init model's normalisation on new data: a feature the model saw still (std at the
    floor) but the data moves gets the data's spread; the others keep the model's std and mean."""
    from diffgrasp_core.representation import NormStats
    from diffgrasp_core.train import widen_stats

    g = torch.Generator().manual_seed(0)
    old = torch.randn(500, MOTION_DIM, generator=g)
    old[:, 7] = 0.2
    new = torch.randn(500, MOTION_DIM, generator=g) * 1.2
    new[:, 7] = 0.2 + 0.3 * torch.randn(500, generator=g)
    obj, bps = torch.randn(500, 12, generator=g), torch.randn(100, 3, generator=g)
    model, data = NormStats.compute(old, obj, bps), NormStats.compute(new, obj, bps)
    out, n = widen_stats(model, data)
    assert n == 1 and torch.equal(out.motion_mean, model.motion_mean)
    assert abs(float(out.motion_std[7]) - 0.3) < 0.05 and float(model.motion_std[7]) <= 1e-3 + 1e-9
    keep = torch.arange(MOTION_DIM) != 7
    assert torch.equal(out.motion_std[keep], model.motion_std[keep]) and torch.equal(out.obj_std, model.obj_std)
