"""The main job: ``python -m sparse_wam_rt demo`` (in process, and --help as a subprocess)."""

import io
import json
import subprocess
import sys

import pytest
import torch

from helpers import read_png
from sparse_wam_rt import cli

KEYS = {"preset", "device", "dtype", "batch", "chunks", "num_steps", "guidance_scale", "full_steps", "core",
        "anchors", "tokens_per_frame", "tokens_per_frame_dense", "pruning_ratio", "sequence_length_dense",
        "sequence_length_sparse", "queries_per_step_dense", "queries_per_step_sparse", "dense_ms", "sparse_ms",
        "speedup", "flops_dense", "flops_sparse", "flops_pct",
        "action_rel_err", "latent_rel_err", "cross_step_overlap", "cross_frame_overlap"}


def test_demo_on_tiny_writes_json_and_heatmap(tmp_path, capsys):
    out_json, out_png = tmp_path / "demo.json", tmp_path / "heat.png"
    rc = cli.main(["demo", "--chunks", "2", "--warmup", "0", "--json", str(out_json), "--heatmap", str(out_png),
                   "--progress", "off"])
    assert rc == 0
    table = capsys.readouterr().out
    for label in ("median latency per chunk", "speedup", "FLOPs (% of dense)", "action chunk rel. error",
                  "cross-step attention overlap", "cross-frame attention overlap", "tokens kept per frame"):
        assert label in table
    r = json.loads(out_json.read_text())
    assert KEYS <= set(r)
    assert r["preset"] == "tiny" and r["tokens_per_frame"] == r["core"] + r["anchors"] == 32
    assert r["tokens_per_frame_dense"] == 96 and r["sequence_length_sparse"] == 96 + 2 * 32 + 16
    assert r["queries_per_step_sparse"] == r["sequence_length_sparse"]  # tiny caches no clean keys
    assert 0 < r["flops_pct"] < 100 and r["speedup"] > 0 and 0 < r["action_rel_err"] < 1
    assert 0 < r["cross_step_overlap"] <= 1 and 0 < r["cross_frame_overlap"] <= 1
    w, h = read_png(out_png).shape[1::-1]
    cell, gap = 12, 6  # two views of 6x8 tokens side by side, two frames stacked
    assert (w, h) == (16 * cell + gap, 2 * 6 * cell + gap)


def test_demo_options_and_keep_all(tmp_path, capsys):
    out_json = tmp_path / "keep_all.json"
    rc = cli.main(["demo", "--preset", "fastwam-joint", "--scaled", "--core", "5", "--anchors", "3", "--chunks", "1",
                   "--warmup", "0", "--seed", "3", "--full-steps", "0,5", "--json", str(out_json),
                   "--progress", "off"])
    assert rc == 0
    r = json.loads(out_json.read_text())
    assert (r["tokens_per_frame"], r["tokens_per_frame_dense"], r["full_steps"]) == (8, 8, [0, 5])
    assert r["action_rel_err"] <= 1e-5 and r["latent_rel_err"] <= 1e-5


def test_demo_rejects_invalid_budgets_before_running(capsys):
    rc = cli.main(["demo", "--core", "90", "--anchors", "10", "--progress", "off"])
    assert rc == 2
    assert "--core + --anchors = 90 + 10 = 100 exceeds tokens per frame Ns = 96" in capsys.readouterr().err


@pytest.mark.parametrize("flag", ["--steps", "--chunks", "--batch"])
def test_demo_rejects_a_zero_count_instead_of_taking_the_default(capsys, flag):
    rc = cli.main(["demo", flag, "0", "--progress", "off"])
    assert rc == 2
    assert f"{flag} must be >= 1, got 0" in capsys.readouterr().err


def test_unknown_preset_is_rejected(capsys):
    with pytest.raises(SystemExit) as err:
        cli.main(["demo", "--preset", "nope"])
    assert err.value.code == 2
    assert "argument --preset: invalid choice: 'nope'" in capsys.readouterr().err


def test_progress_bar():
    stream = io.StringIO()
    bar = cli.Progress(4, True, label="demo", width=8, stream=stream)
    for _ in range(4):
        bar.step("x")
    bar.close()
    assert "[####....] 2/4" in stream.getvalue() and "[########] 4/4" in stream.getvalue()
    silent = io.StringIO()
    cli.Progress(4, False, stream=silent).step()
    assert silent.getvalue() == ""
    with pytest.raises(ValueError, match="Progress mode must be 'bar', 'lines' or 'off', got 'loud'"):
        cli.Progress(4, "loud")


def test_progress_lines_for_a_log():
    readings = iter([0.0, 3.0, 12.0, 13.0, 30.0])  # start, then one reading per step
    stream = io.StringIO()
    log = cli.Progress(4, "lines", label="demo tiny", stream=stream, every_s=10.0, clock=lambda: next(readings))
    for note in ("a", "b", "c", "d"):
        log.step(note)
    log.close()
    # step 1 at 3 s: not due; step 2 at 12 s: due; step 3 at 13 s: not; step 4: the end, after a line
    assert stream.getvalue() == "demo tiny: 2/4 b (12 s)\ndemo tiny: 4/4 d (30 s)\n"
    quiet = io.StringIO()
    fast = cli.Progress(3, "lines", stream=quiet, every_s=1e9)
    for _ in range(3):
        fast.step()
    assert quiet.getvalue() == ""  # a short run writes nothing


def test_demo_names_its_flags_in_settings_errors(capsys, monkeypatch):
    monkeypatch.setattr("sparse_wam_rt.models.presets.build_model",
                        lambda *a, **k: (_ for _ in ()).throw(AssertionError("built a model")))
    for argv, message in ((["--core", "-1"], "error: --core must be >= 0, got -1"),
                          (["--full-steps", "1"], "error: --full-steps must contain step 0"),
                          (["--backend", "graphs"], "error: --backend graphs: backend 'graphs' needs a CUDA "
                                                    "device, got cpu")):
        assert cli.main(["demo", "--progress", "off", *argv]) == 2
        assert message in capsys.readouterr().err
    monkeypatch.undo()  # the budget is checked against the model's layout, at enable()
    assert cli.main(["demo", "--progress", "off", "--anchors", "90"]) == 2
    assert "error: --core + --anchors = 20 + 90 = 110 exceeds tokens per frame Ns = 96" in capsys.readouterr().err


def test_demo_refuses_a_seed_outside_its_range(capsys):
    with pytest.raises(SystemExit):
        cli.main(["demo", "--seed", str(2**64 - 1)])
    assert "argument --seed: expected 0 <= seed < 2**32, got 18446744073709551615" in capsys.readouterr().err


def test_a_failed_run_is_one_line_with_exit_status_1(capsys, monkeypatch):
    def out_of_memory(*a, **k):
        raise RuntimeError("DefaultCPUAllocator: can't allocate memory: you tried to allocate 1 bytes.\n"
                           "Exception raised from allocate_cpu at ...")
    monkeypatch.setattr("sparse_wam_rt.models.presets.build_model", out_of_memory)
    monkeypatch.delenv("SPARSE_WAM_RT_DEBUG", raising=False)
    assert cli.main(["demo", "--progress", "off"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error (RuntimeError): DefaultCPUAllocator: can't allocate memory") and "allocate_cpu" not in err
    monkeypatch.setenv("SPARSE_WAM_RT_DEBUG", "1")
    with pytest.raises(RuntimeError, match="allocate_cpu"):
        cli.main(["demo", "--progress", "off"])


def test_demo_warns_before_hours_of_cpu_work(capsys, monkeypatch):
    monkeypatch.setattr(cli, "_physical_memory", lambda: 1 << 50)  # the weights "fit"; stop at the build
    monkeypatch.setattr("sparse_wam_rt.models.presets.build_model",
                        lambda *a, **k: (_ for _ in ()).throw(MemoryError("stop here")))
    assert cli.main(["demo", "--preset", "cosmos3-edge", "--progress", "off"]) == 1
    err = capsys.readouterr().err
    assert "note: cosmos3-edge makes 13 chunks of up to" in err and "--scaled runs the same layout" in err
    assert cli.main(["demo", "--preset", "tiny", "--progress", "off"]) == 1  # small: no note
    assert "note:" not in capsys.readouterr().err


def test_demo_table_without_a_sparse_step(tmp_path, capsys):
    out_json = tmp_path / "all_full.json"
    assert cli.main(["demo", "--chunks", "1", "--warmup", "0", "--steps", "2", "--full-steps", "0,1",
                     "--json", str(out_json), "--progress", "off"]) == 0
    table = capsys.readouterr().out
    assert "n/a (no sparse step)" in table and "(20 core + 12 anchors)" not in table
    assert json.loads(out_json.read_text())["sparse_steps"] == 0


def test_help_lists_the_subcommands():
    run = subprocess.run([sys.executable, "-m", "sparse_wam_rt", "--help"], capture_output=True, text=True,
                         timeout=120)
    assert run.returncode == 0
    assert "demo" in run.stdout and "presets" in run.stdout


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_demo_on_cuda_bf16(tmp_path):
    out_json = tmp_path / "cuda.json"
    rc = cli.main(["demo", "--device", "cuda", "--dtype", "bfloat16", "--chunks", "3", "--warmup", "1",
                   "--json", str(out_json), "--progress", "off"])
    assert rc == 0
    r = json.loads(out_json.read_text())
    resolved = f"cuda:{torch.cuda.current_device()}"  # what "--device cuda" is reported as
    assert r["device"] == resolved and r["speedup"] > 0 and r["action_rel_err"] < 0.2


@pytest.mark.parametrize("argv, message", [
    (["--device", "foo"], "--device: expected cpu, cuda or cuda:N, got 'foo'"),
    (["--device", "meta"], "--device: expected cpu, cuda or cuda:N, got 'meta'"),
    (["--json", "/nonexistent/figures.json"], "--json /nonexistent/figures.json: the folder /nonexistent does not exist"),
    (["--heatmap", "/nonexistent/h.png"], "--heatmap /nonexistent/h.png: the folder /nonexistent does not exist"),
    (["--json", "/tmp"], "--json /tmp: is a folder; expected a file path"),
    (["--heatmap", "/tmp/no_such_folder_yet/"], "--heatmap /tmp/no_such_folder_yet/: is a folder"),
])
def test_demo_rejects_a_bad_device_or_output_path_before_running(argv, message, capsys, monkeypatch):
    monkeypatch.setattr("sparse_wam_rt.models.presets.build_model",
                        lambda *a, **k: (_ for _ in ()).throw(AssertionError("built a model")))
    assert cli.main(["demo", "--progress", "off", *argv]) == 2
    assert message in capsys.readouterr().err


def test_parse_device_resolves_cuda_to_an_indexed_device(monkeypatch):
    # A pretend two-GPU machine whose current device is 1: a bare "cuda" is
    # that device (torch.cuda.set_device refuses a device without an index).
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    monkeypatch.setattr(torch.cuda, "current_device", lambda: 1)
    assert cli.parse_device("cuda") == torch.device("cuda", 1)
    assert cli.parse_device("cuda:0") == torch.device("cuda", 0)
    assert cli.parse_device("cpu") == torch.device("cpu")
    with pytest.raises(ValueError, match=r"--device cuda:2: this machine has 2 CUDA device\(s\)"):
        cli.parse_device("cuda:2")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    with pytest.raises(ValueError, match="--gpu cuda: no CUDA device is available"):
        cli.parse_device("cuda", flag="--gpu")


def test_demo_refuses_a_preset_that_cannot_fit_in_host_memory(capsys, monkeypatch):
    monkeypatch.setattr(cli, "_physical_memory", lambda: 4 << 30)
    monkeypatch.setattr("sparse_wam_rt.models.presets.build_model",
                        lambda *a, **k: (_ for _ in ()).throw(AssertionError("built a model")))
    assert cli.main(["demo", "--preset", "cosmos3-edge", "--progress", "off"]) == 2
    err = capsys.readouterr().err
    assert "--preset cosmos3-edge: its" in err and "this machine has 4.0 GiB: add --scaled" in err


def test_demo_rejects_an_empty_full_steps_list(capsys):
    with pytest.raises(SystemExit):
        cli.main(["demo", "--full-steps", ","])
    assert "expected at least one step number, got ','" in capsys.readouterr().err
