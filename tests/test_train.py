"""End to end: a tiny training run through `puup train`, export, then `puup upsample --model`."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

pytest.importorskip("torch")

from puup.cli import app  # noqa: E402

runner = CliRunner()


@pytest.fixture(scope="module")
def mesh_folders(tmp_path_factory):
    from puup._open3d import import_open3d

    o3d = import_open3d()
    root = tmp_path_factory.mktemp("meshes")
    (root / "train").mkdir()
    (root / "val").mkdir()
    o3d.io.write_triangle_mesh(str(root / "train" / "sphere.ply"), o3d.geometry.TriangleMesh.create_sphere(1.0, 30))
    o3d.io.write_triangle_mesh(str(root / "train" / "torus.obj"), o3d.geometry.TriangleMesh.create_torus(1.0, 0.4, 40, 20))
    (root / "train" / "broken.off").write_text("OFF\nnot a mesh\n")
    o3d.io.write_triangle_mesh(str(root / "val" / "box.ply"), o3d.geometry.TriangleMesh.create_box().subdivide_midpoint(3))
    return root


@pytest.fixture(scope="module")
def trained_run(mesh_folders, tmp_path_factory):
    runs = tmp_path_factory.mktemp("runs")
    args = ["train", str(mesh_folders / "train"), "--runs", str(runs), "--name", "tiny", "--steps", "2",
            "--batch-size", "2", "--patches-per-mesh", "3", "--quiet", "--seed", "1"]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.stderr + str(res.exception)
    return runs / "tiny", res, args


def test_train_writes_run_folder_and_model(trained_run):
    run, res, _ = trained_run
    assert res.stdout.strip() == str(run / "model.onnx")
    for name in ("config.json", "log.jsonl", "last.pt", "best.pt", "model.onnx"):
        assert (run / name).is_file(), name
    val = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines() if "val_cd" in line]
    assert val and np.isfinite(val[-1]["val_cd"]) and val[-1]["step"] == 2


def test_exported_model_carries_provenance(trained_run):
    from puup.model import Model

    run, _, _ = trained_run
    meta = Model(run / "model.onnx").info.metadata
    assert meta["training"]["recipe"] == "fast" and meta["training"]["steps"] == 2
    assert meta["training"]["patches"] == 6  # 3 per readable mesh; broken.off skipped
    assert "val_cd" in meta["metrics"]


def test_upsample_with_trained_model_needs_no_other_flag(trained_run, tmp_path):
    run, _, _ = trained_run
    pts = np.random.default_rng(0).normal(size=(700, 3))
    src = tmp_path / "s.xyz"
    np.savetxt(src, pts / np.linalg.norm(pts, axis=1, keepdims=True))
    res = runner.invoke(app, ["upsample", str(src), "--model", str(run / "model.onnx"), "-q"])
    assert res.exit_code == 0, res.stderr
    assert len(np.loadtxt(tmp_path / "s_x4.xyz")) == 2800


def test_resume_continues_from_last_step(trained_run):
    run, _, args = trained_run
    more = [a if a != "2" else "3" for a in args] + ["--resume"]
    res = runner.invoke(app, more)
    assert res.exit_code == 0, res.stderr
    import torch

    assert torch.load(run / "last.pt", weights_only=False)["step"] == 3


def test_existing_run_without_resume_exits_2(trained_run):
    _, _, args = trained_run
    res = runner.invoke(app, args)
    assert res.exit_code == 2 and "pass --resume" in res.stderr


def test_train_rejects_missing_folder(tmp_path):
    res = runner.invoke(app, ["train", str(tmp_path / "nope")])
    assert res.exit_code == 2 and "is not a folder" in res.stderr


def test_train_rejects_unknown_config(mesh_folders, tmp_path):
    res = runner.invoke(app, ["train", str(mesh_folders / "train"), "--config", "huge", "--runs", str(tmp_path)])
    assert res.exit_code == 2 and "unknown config 'huge'" in res.stderr


def test_init_starts_a_new_run_from_checkpoint_weights(trained_run, mesh_folders, tmp_path):
    import torch

    run, _, _ = trained_run
    args = ["train", str(mesh_folders / "train"), "--runs", str(tmp_path), "--name", "warm", "--steps", "0",
            "--batch-size", "2", "--patches-per-mesh", "3", "--quiet", "--init", str(run / "best.pt"), "--no-export"]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.stderr + str(res.exception)
    source = torch.load(run / "best.pt", weights_only=False)["model"]
    warm = torch.load(tmp_path / "warm" / "last.pt", weights_only=False)
    assert warm["step"] == 0
    assert all(torch.equal(source[k], warm["model"][k]) for k in source)


def test_init_rejects_missing_file_and_other_recipe(trained_run, mesh_folders, tmp_path):
    run, _, _ = trained_run
    base = ["train", str(mesh_folders / "train"), "--runs", str(tmp_path), "--steps", "1", "--quiet"]
    res = runner.invoke(app, [*base, "--name", "a", "--init", str(tmp_path / "none.pt")])
    assert res.exit_code == 2 and "--init" in res.stderr and "is not a file" in res.stderr
    res = runner.invoke(app, [*base, "--name", "b", "--init", str(run / "best.pt"), "--config", "paper"])
    assert res.exit_code == 2 and "different network" in res.stderr


def test_train_rejects_input_fractions_over_one(mesh_folders, tmp_path):
    res = runner.invoke(app, ["train", str(mesh_folders / "train"), "--runs", str(tmp_path), "--nonuniform", "0.6", "--fps-inputs", "0.5"])
    assert res.exit_code == 2 and "sum to at most 1" in res.stderr


def test_repulsion_width_follows_the_recipe_and_the_option(trained_run, mesh_folders, tmp_path, monkeypatch):
    import training.losses as losses
    from training.config import CONFIGS

    assert CONFIGS["paper"].loss.repulsion_h == 0.03 and CONFIGS["fast"].loss.repulsion_h == 0.03
    run, _, _ = trained_run
    assert json.loads((run / "config.json").read_text())["config"]["loss"]["repulsion_h"] == 0.03
    seen = []
    real = losses.total_loss
    monkeypatch.setattr(losses, "total_loss", lambda *a, **kw: seen.append(kw["h"]) or real(*a, **kw))
    args = ["train", str(mesh_folders / "train"), "--runs", str(tmp_path), "--name", "h", "--steps", "1", "--batch-size", "2",
            "--patches-per-mesh", "3", "--quiet", "--no-export", "--val-every", "0", "--repulsion-h", "0.05"]
    res = runner.invoke(app, args)
    assert res.exit_code == 0, res.stderr + str(res.exception)
    assert seen == [0.05]
    res = runner.invoke(app, [*args[:4], "--name", "h0", "--repulsion-h", "0"])
    assert res.exit_code == 2 and "--repulsion-h must be > 0, got 0.0" in res.stderr


def test_init_from_a_model_file_loads_its_weights_without_pickle():
    import torch

    from puup.model import Model, default_model_path
    from training.config import FAST
    from training.loop import load_init_checkpoint
    from training.network import PUNet

    ckpt = load_init_checkpoint(default_model_path(), FAST)
    net = PUNet(FAST.network)
    net.load_state_dict(ckpt["model"])
    net.eval()
    x = np.random.default_rng(0).normal(size=(2, 256, 3)).astype(np.float32)
    x /= np.linalg.norm(x, axis=2).max(axis=1)[:, None, None]
    with torch.no_grad():
        ours = net(torch.from_numpy(x)).numpy()
    assert np.abs(ours - Model().run(x)).max() < 1e-5


def test_init_from_a_model_of_another_recipe_is_refused():
    from puup.model import default_model_path
    from training.config import PAPER
    from training.loop import load_init_checkpoint

    with pytest.raises(ValueError, match="different network than this recipe"):
        load_init_checkpoint(default_model_path(), PAPER)


def test_config_json_holds_the_full_resolved_config(trained_run):
    from test_config import dict_paths, leaf_paths

    from training.config import CONFIGS, TrainConfig

    run, _, _ = trained_run
    saved = json.loads((run / "config.json").read_text())
    cfg = TrainConfig.from_dict(saved["config"])
    assert dict_paths(saved["config"]) == leaf_paths(cfg)  # every field, none left to a default elsewhere
    # the recipe with the command line's overrides (the resume test may have rerun it with other values)
    assert saved["options"]["recipe"] == "fast"
    assert set(saved["options"]["overrides"]) == {"seed", "schedule.batch_size", "patches.patches_per_mesh"}
    assert cfg == CONFIGS["fast"].with_overrides(saved["options"]["overrides"]) and cfg.patches.patches_per_mesh == 3
    from puup.model import Model

    recorded = TrainConfig.from_dict(Model(run / "model.onnx").info.metadata["training"]["config"])
    assert (recorded.network, recorded.patches, recorded.seed) == (cfg.network, cfg.patches, 1)


@pytest.mark.parametrize(
    ("flags", "message"),
    [
        (["--repulsion-h", "-1"], "--repulsion-h must be > 0, got -1.0"),
        (["--loss", "l2"], "--loss must be one of emd, chamfer, got 'l2'"),
        (["--batch-size", "0"], "--batch-size must be an integer >= 1, got 0"),
        (["--lr", "0"], "--lr must be a finite number > 0, got 0.0"),
        (["--jitter", "-0.1"], "shift_max and --jitter must be >= 0"),
        (["--noise", "-0.1"], "--noise must be >= 0 and --noise-fraction in [0, 1], got -0.1, 0.5"),
        (["--noise-fraction", "1.5"], "--noise must be >= 0 and --noise-fraction in [0, 1], got 0.0, 1.5"),
        (["--nonuniform", "1.5"], "--nonuniform must be in [0, 1], got 1.5"),
        (["--fps-inputs", "-0.5"], "--fps-inputs must be in [0, 1 - --nonuniform], got -0.5 with --nonuniform 0.0"),
        (["--val-every", "-1"], "--val-every must be an integer >= 0, got -1"),
        (["--val-noise", "-0.01"], "--val-noise must hold finite levels >= 0, got (-0.01,)"),
        (["--val-noise", "abc"], "--val-noise must be comma-separated numbers"),
        (["--seed", "-1"], "--seed must be an integer >= 0, got -1"),
        (["--patches-per-mesh", "0"], "--patches-per-mesh must be an integer >= 1, got 0"),
        (["--config", "fsat"], "--config must be one of paper, fast: unknown config 'fsat'; did you mean 'fast'?"),
        (["--steps", "-1"], "--steps must be an integer >= 0, got -1"),
        (["--max-minutes", "0"], "--max-minutes must be a finite number > 0, got 0.0"),
        (["--threads", "0"], "--threads must be an integer >= 1, got 0"),
        (["--device", "gpu"], "--device must be cpu, cuda, cuda:N or mps, got 'gpu'"),
        (["--name", "a/b"], "--name must be a folder name"),
        (["--val", "/nonexistent/val"], "--val /nonexistent/val is not a folder"),
        (["--resume"], "--resume needs "),
        (["--denoised-noise", "0.02,0.01"], "--denoised-noise must be () or (low, high) with 0 < low <= high, got (0.02, 0.01)"),
    ],
)
def test_bad_options_are_one_error_line_naming_the_flag(mesh_folders, tmp_path, flags, message):
    res = runner.invoke(app, ["train", str(mesh_folders / "train"), "--runs", str(tmp_path / "runs"), "--quiet", *flags])
    lines = res.stderr.strip().splitlines()
    assert res.exit_code == 2 and len(lines) == 1 and lines[0].startswith("Error: "), res.stderr
    assert message in lines[0]
    assert not (tmp_path / "runs").exists()  # refused before any work


def test_crafted_checkpoints_are_refused_by_init_and_resume_without_running_code(mesh_folders, tmp_path):
    from test_checkpoint import write_hostile_checkpoint

    marker = tmp_path / "marker"
    hostile = tmp_path / "hostile.pt"
    write_hostile_checkpoint(hostile, marker)
    run = tmp_path / "runs" / "r"
    run.mkdir(parents=True)
    write_hostile_checkpoint(run / "last.pt", marker)
    base = ["train", str(mesh_folders / "train"), "--runs", str(tmp_path / "runs"), "--steps", "1", "--quiet"]
    for flags, name in (["--name", "new", "--init", str(hostile)], hostile), (["--name", "r", "--resume"], run / "last.pt"):
        res = runner.invoke(app, [*base, *flags])
        lines = res.stderr.strip().splitlines()
        assert res.exit_code == 2 and len(lines) == 1, res.stderr
        assert f"{name} is not a puup training checkpoint" in lines[0] and "refused without running it" in lines[0]
        assert not marker.exists()
    assert sorted(p.name for p in (tmp_path / "runs").iterdir()) == ["r"]


def test_cpu_budget_ends_the_run_and_every_line_carries_cpu_time(mesh_folders, tmp_path):
    import time

    runs = tmp_path / "runs"
    t0 = time.process_time()
    res = runner.invoke(app, ["train", str(mesh_folders / "train"), "--runs", str(runs), "--name", "cpu", "--quiet",
                              "--max-cpu-minutes", "0.05", "--batch-size", "2", "--patches-per-mesh", "3",
                              "--val-every", "0", "--no-export"])
    spent = time.process_time() - t0
    assert res.exit_code == 0, res.stderr + str(res.exception)
    lines = [json.loads(line) for line in (runs / "cpu" / "log.jsonl").read_text().splitlines()]
    val = [r for r in lines if "val_cd" in r]
    assert len(val) == 1 and val[0]["step"] >= 1  # stopped by the budget, validated once at the end
    assert 3.0 <= val[0]["cpu"] <= spent  # the 3 s budget was used, measured as this process's CPU time
    from training.checkpoint import load_checkpoint

    assert load_checkpoint(runs / "cpu" / "last.pt")["cpu_elapsed"] >= val[0]["cpu"]


def test_set_overrides_any_setting_and_bad_items_are_one_line(mesh_folders, tmp_path):
    runs = tmp_path / "runs"
    base = ["train", str(mesh_folders / "train"), "--runs", str(runs), "--quiet", "--steps", "1", "--batch-size", "2",
            "--patches-per-mesh", "3", "--no-export"]
    res = runner.invoke(app, [*base, "--name", "set", "--set", "loss.alpha=0", "--set", "network.aggregation=last",
                              "--set", "validation.val_nuc_disks=20"])
    assert res.exit_code == 0, res.stderr + str(res.exception)
    cfg = json.loads((runs / "set" / "config.json").read_text())["config"]
    assert cfg["loss"]["alpha"] == 0 and cfg["network"]["aggregation"] == "last"
    val = [json.loads(line) for line in (runs / "set" / "log.jsonl").read_text().splitlines() if "val_cd" in line]
    assert 0 < val[-1]["val_nuc"] < 2  # NUC at 0.2 % over the val box's 20 disks
    for flags, message in [
        (["--set", "loss.alpha"], "--set needs SECTION.FIELD=VALUE, e.g. --set loss.alpha=0, got 'loss.alpha'"),
        (["--set", "loss.alpah=0"], "unknown setting 'loss.alpah'; did you mean 'alpha'"),
        (["--set", "network.backbone=dgcnn"], "backbone must be one of pointnet++, pointnet, got 'dgcnn'"),
        (["--set", "loss.kind=emd", "--loss", "chamfer"], "--set loss.kind repeats --loss; give the setting once"),
        (["--set", "seed=1", "--set", "seed=2"], "--set seed is given twice"),
        (["--max-cpu-minutes", "0"], "--max-cpu-minutes must be a finite number > 0, got 0.0"),
    ]:
        res = runner.invoke(app, [*base, "--name", "bad", *flags])
        lines = res.stderr.strip().splitlines()
        assert res.exit_code == 2 and len(lines) == 1 and message in lines[0], (flags, res.stderr)
    assert not (runs / "bad").exists()


@pytest.mark.parametrize("setting", ["network.backbone=pointnet", "network.aggregation=last"])
def test_ablation_networks_export_and_upsample(mesh_folders, tmp_path, setting):
    from puup.model import Model

    runs = tmp_path / "runs"
    res = runner.invoke(app, ["train", str(mesh_folders / "train"), "--runs", str(runs), "--name", "abl", "--quiet",
                              "--steps", "1", "--batch-size", "2", "--patches-per-mesh", "3", "--val-every", "0",
                              "--set", setting])
    assert res.exit_code == 0, res.stderr + str(res.exception)
    model = Model(runs / "abl" / "model.onnx")
    key, _, value = setting.partition("=")
    assert model.info.metadata["network"][key.split(".")[1]] == value
    out = model.run(np.random.default_rng(0).uniform(-0.5, 0.5, (2, 256, 3)).astype(np.float32))
    assert out.shape == (2, 1024, 3) and np.isfinite(out).all()


def test_denoised_pairs_train_a_noise_model_validated_on_noisy_inputs(mesh_folders, tmp_path):
    runs = tmp_path / "runs"
    res = runner.invoke(app, ["train", str(mesh_folders / "train"), "--runs", str(runs), "--name", "noisy", "--steps", "1",
                              "--batch-size", "2", "--denoised-noise", "0.008,0.012", "--set", "denoised.cloud_points=512",
                              "--set", "denoised.draws=1", "--set", "denoised.patches_per_cloud=2", "--seed", "1"])
    assert res.exit_code == 0, res.stderr + str(res.exception)
    assert "4 denoised pairs from 2 of 2 noisy clouds" in res.stderr  # broken.off skipped; sphere and torus, 2 each
    assert f"--noisy-model {runs / 'noisy' / 'model.onnx'}" in res.stderr.replace("\n", "")  # rich wraps lines
    val = [json.loads(line) for line in (runs / "noisy" / "log.jsonl").read_text().splitlines() if "val_cd" in line]
    # Noisy val inputs only, at the ends of the pairs' noise range (no --val-noise given), through the noisy path.
    assert len(val) == 1 and sorted(val[0]["per_shape_cd"]) == ["box@0.008", "box@0.012"]
    saved = json.loads((runs / "noisy" / "config.json").read_text())
    assert saved["config"]["denoised"]["noise"] == [0.008, 0.012] and saved["config"]["denoised"]["draws"] == 1


@pytest.mark.parametrize("value", ["0.01", "a,b", "0.01,0.02,0.03"])
def test_denoised_noise_needs_two_levels(mesh_folders, tmp_path, value):
    res = runner.invoke(app, ["train", str(mesh_folders / "train"), "--runs", str(tmp_path / "runs"), "--quiet",
                              "--denoised-noise", value])
    lines = res.stderr.strip().splitlines()
    assert res.exit_code == 2 and len(lines) == 1 and "--denoised-noise must be two numbers LOW,HIGH" in lines[0], res.stderr
    assert not (tmp_path / "runs").exists()


def test_each_checkpoint_carries_its_own_validation(mesh_folders, tmp_path):
    from training.checkpoint import load_checkpoint

    runs = tmp_path / "runs"
    res = runner.invoke(app, ["train", str(mesh_folders / "train"), "--runs", str(runs), "--name", "m", "--steps", "2",
                              "--val-every", "1", "--batch-size", "2", "--patches-per-mesh", "3", "--quiet", "--no-export"])
    assert res.exit_code == 0, res.stderr + str(res.exception)
    val = {r["step"]: r["val_cd"] for r in map(json.loads, (runs / "m" / "log.jsonl").read_text().splitlines()) if "val_cd" in r}
    assert sorted(val) == [1, 2]
    last, best = load_checkpoint(runs / "m" / "last.pt"), load_checkpoint(runs / "m" / "best.pt")
    assert last["step"] == 2 and last["metrics"] == {"val_cd": val[2], "val_p2s": last["metrics"]["val_p2s"], "step": 2}
    best_step = min(val, key=val.get)
    assert best["step"] == best_step and best["metrics"]["step"] == best_step and best["metrics"]["val_cd"] == val[best_step]
