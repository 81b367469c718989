"""The OMOMO baselines: each stage trains on the fixture data, saves and loads, and the three
methods generate end to end through the API and the CLI."""
import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from diffgrasp_core.api import GraspRequest, RequestError, generate
from diffgrasp_core.baselines import METHODS, TASKS, load_baseline, target_of_motion
from diffgrasp_core.checkpoint import CheckpointError, load_model
from diffgrasp_core.data.dataset import WindowDataset
from diffgrasp_core.data.fixture import write_fixture_dataset
from diffgrasp_core.train import TrainConfig, train

from .conftest import REPO
from .test_sampling import box, lift_keys  # noqa: F401  (fixture)


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    """The four stage networks, each trained briefly on the fixture data: {task: log}, folder."""
    root = write_fixture_dataset(tmp_path_factory.mktemp("fxb"), n_clips=4, frames=48)
    folder = root / "baselines"
    logs = {}
    for t in TASKS:
        out = train(TrainConfig(data=str(root), out=str(folder / t), preset="tiny", steps=60, batch=4, workers=0,
                                log_every=20, ckpt_every=60, val_every=1000, stats_windows=20, stride=6, lr=2e-3,
                                task=t), progress=lambda *a: None)
        logs[t] = [json.loads(l) for l in (out / "train_log.jsonl").read_text().splitlines()]
    return logs, folder, root


def test_each_stage_trains_and_saves(trained):
    logs, folder, root = trained
    for t, log in logs.items():
        assert log[-1]["step"] == 60 and log[-1]["total"] < 0.8 * log[0]["total"], (t, log[0]["total"], log[-1]["total"])
        m = load_model(folder / t)
        assert m.config["train"]["task"] == t
        assert m.net.cfg.motion_dim == TASKS[t].dim and m.stats.motion_mean.shape == (TASKS[t].dim,)
        assert m.net.cfg.conditions == TASKS[t].conditions and m.net.id_mlp is None  # no identity input
        assert (m.net.hands_mlp is not None) == ("hands" in TASKS[t].conditions)
    for method, stages in METHODS.items():
        assert list(load_baseline(folder, method)) == list(stages)


def test_targets_match_the_data(trained):
    _, _, root = trained
    ds = WindowDataset(root, "train", stride=6)
    it = ds[0]
    hands = TASKS["hands"].target(it)
    assert hands.shape == (30, 6)
    assert torch.allclose(hands.view(30, 2, 3), it["joints"][:, [20, 21]])
    # the hands target is recovered from a full motion tensor (kappa + centroid): long clips impose it
    assert torch.allclose(target_of_motion("hands", it["motion"], it["obj"]), hands, atol=1e-5)
    assert TASKS["body"].dim == 3 + 22 * 6 and TASKS["body_fingers"].dim == 3 + 52 * 6 and TASKS["fingers"].dim == 180


@pytest.mark.parametrize("method", list(METHODS))
def test_methods_generate(trained, box, method):  # noqa: F811
    _, folder, _ = trained
    req = GraspRequest(fps=15.0, keyframes=lift_keys(seconds=3.0), vertices=box[0], faces=box[1], model=str(folder),
                       method=method, steps=8, samples=2)
    m = generate(req)
    assert m.poses.shape == (len(m.frames), 165) and np.isfinite(m.poses).all() and len(m.alternatives) == 1
    fingers = m.poses[:, 25 * 3:]
    # the fixture's hands are flat, so predicted fingers are near the rest pose, but only
    # plain OMOMO's are exactly the rest pose
    if method == "omomo":
        assert np.abs(fingers).max() < 1e-7  # plain OMOMO keeps the hands' rest pose
    else:
        assert np.abs(fingers).max() > 1e-5  # V2 / V3 predict the fingers
    assert np.abs(m.poses[:, 22 * 3:25 * 3]).max() < 1e-7  # jaw and eyes at rest
    assert "support_ratio" in m.metrics


def test_baseline_errors(trained, box, tmp_path):  # noqa: F811
    _, folder, _ = trained
    base = dict(fps=15.0, keyframes=lift_keys(), vertices=box[0], faces=box[1], steps=4)
    with pytest.raises(RequestError, match="unknown method"):
        generate(GraspRequest(model=str(folder), method="omomo-v9", **base))
    with pytest.raises(RequestError, match="has no 'fingers' model"):
        (tmp_path / "b").mkdir()
        import shutil

        for t in ("hands", "body"):
            shutil.copytree(folder / t, tmp_path / "b" / t)
        generate(GraspRequest(model=str(tmp_path / "b"), method="omomo-v3", **base))
    with pytest.raises(CheckpointError, match="holds a 'body' model, not 'hands'"):
        shutil.copytree(folder / "body", tmp_path / "c" / "hands")
        shutil.copytree(folder / "body", tmp_path / "c" / "body")
        load_baseline(tmp_path / "c", "omomo")


def test_cli_method(trained, box, tmp_path):  # noqa: F811
    import trimesh

    _, folder, _ = trained
    obj = tmp_path / "box.ply"
    trimesh.Trimesh(box[0], box[1]).export(obj)
    mot = tmp_path / "MOTION.json"
    mot.write_text(json.dumps({"fps": 15, "keyframes": lift_keys()}))
    out = tmp_path / "omomo.npz"
    r = subprocess.run([sys.executable, "-m", "diffgrasp_core", "generate", "--object", str(obj), "--motion", str(mot),
                        "--out", str(out), "--method", "omomo-v3", "--model", str(folder), "--steps", "4", "--quiet"],
                       cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stderr
    with np.load(out) as z:
        assert z["poses"].shape[1] == 165
    r = subprocess.run([sys.executable, "-m", "diffgrasp_core", "generate", "--object", str(obj), "--motion", str(mot),
                        "--out", str(out), "--method", "omomo", "--model", str(tmp_path / "nothing"), "--quiet"],
                       cwd=REPO, capture_output=True, text=True, timeout=300)
    assert r.returncode == 2 and "no 'hands' model" in r.stderr


def test_teacher_baseline_holds_the_object(tmp_path):
    """The generator as a method: given only the fixture clip's object motion, it grasps and
    carries it (scored against the clip like every method)."""
    from diffgrasp_core.evaluation import teacher_baseline

    root = write_fixture_dataset(tmp_path, n_clips=1, frames=40)
    r = teacher_baseline(root, "train", 1)
    assert r["clips"] == 1 and r["failed"] == 0
    assert r["support_ratio"] > 0.9 and r["contact_f1"] > 0.5 and r["hands_jpe"] < 20, r
