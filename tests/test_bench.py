"""CPU smoke tests of the kernel benchmark's command line (bench/kernels.py):
a one-section run writes only that section's rows, and the targets of the
sections left out say so instead of failing or reading as measured."""

import importlib.util
import json
import pathlib

import pytest

BENCH = pathlib.Path(__file__).resolve().parents[1] / "bench" / "kernels.py"


@pytest.fixture(scope="module")
def kernels():
    spec = importlib.util.spec_from_file_location("bench_kernels", BENCH)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_one_section_writes_only_its_rows(kernels, tmp_path, capsys):
    out = tmp_path / "k.json"
    assert kernels.main(["--device", "cpu", "--quick", "--sections", "selection", "--json", str(out)]) == 0
    data = json.loads(out.read_text())
    ops = {r["op"] for r in data["rows"]}
    assert ops == {"layer_quality", "select_tokens"}
    assert all(r["kernel_us"] > 0 for r in data["rows"])
    left_out = {t["key"]: t for t in data["targets"]}
    for key in ("scores_large_pct_copy", "pack_pct_copy", "merge_pct_copy"):
        assert left_out[key]["value"] is None and "not measured" in left_out[key]["detail"]
    # The selection target is read with the L2 flushed and warm; the warm
    # reading needs CUDA graphs, so on the cpu it is absent, not made up.
    assert all(r["warm_graph_us"] is None for r in data["rows"] if r["op"] == "select_tokens")
    for key in ("select_edge_us", "select_edge_warm_us"):
        assert left_out[key]["value"] is None and "GPU run" in left_out[key]["detail"]
    assert "select_tokens" in capsys.readouterr().out


def test_unknown_section_is_rejected(kernels, capsys):
    with pytest.raises(SystemExit) as exc:
        kernels.main(["--device", "cpu", "--sections", "selection,bogus"])
    assert exc.value.code == 2
    assert "--sections" in capsys.readouterr().err


def _load(path: pathlib.Path, name: str):
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


ROOT = pathlib.Path(__file__).resolve().parents[1]


def test_e2e_keeps_pilots_breakdown_of_a_cpu_run(tmp_path):
    # Pilot's pieces are measured right after the first sparse variant, so the
    # breakdown is in the JSON even when later variants never run.
    e2e = _load(ROOT / "bench" / "e2e.py", "bench_e2e")
    out = tmp_path / "e2e.json"
    assert e2e.main(["--device", "cpu", "--presets", "tiny", "--backends", "eager",
                     "--runs", "2", "--warmup", "1", "--json", str(out)]) == 0
    row = json.loads(out.read_text())["presets"][0]
    assert set(row["variants"]) == {"dense eager", "sparse eager"}
    overhead = row["pilot_overhead"]
    assert overhead["reference_variant"] == "sparse eager"
    assert set(overhead["parts_ms"]) == {"scoring", "selection", "packing", "merging"}
    assert all(v > 0 for v in overhead["parts_ms"].values())
    assert overhead["total_pct"] == pytest.approx(100 * sum(overhead["parts_ms"].values()) / overhead["chunk_ms"])
    # An eager chunk scores layer by layer, and so does the piece read against it.
    assert overhead["parts_ms"]["scoring"] == overhead["scoring_per_layer_ms"]
    assert overhead["parts_timed"] == "eagerly, each piece alone; scoring one launch per layer"


def test_e2e_reads_the_scoring_piece_as_the_reference_backend_runs_it():
    """Against a graphs chunk the scoring piece is the grouped one (what the
    engine runs there by default); against an eager chunk, the per-layer one;
    with scoring_group_bytes=0 never grouped, with an explicit budget always."""
    from sparse_wam_rt.models import get_preset
    from sparse_wam_rt.pilot import SparseConfig

    e2e = _load(ROOT / "bench" / "e2e.py", "bench_e2e_pieces")
    cfg = get_preset("tiny")
    parts = dict(scoring=4.0, scoring_grouped=1.0, selection=0.5, packing=0.25, merging=0.25)
    results = {"sparse eager": dict(median_ms=200.0), "sparse graphs": dict(median_ms=100.0)}
    base = SparseConfig.for_preset("tiny")
    o = e2e.summarise("tiny", cfg, base, results, parts)["pilot_overhead"]
    assert o["reference_variant"] == "sparse graphs" and o["parts_ms"]["scoring"] == 1.0
    assert o["parts_timed"] == "eagerly, each piece alone; scoring grouped as the engine does on graphs"
    assert o["total_pct"] == pytest.approx(2.0) and o["total_pct_vs_sparse_eager"] == pytest.approx(2.5)
    o = e2e.summarise("tiny", cfg, base, {"sparse eager": dict(median_ms=200.0)}, parts)["pilot_overhead"]
    assert o["parts_ms"]["scoring"] == 4.0 and o["total_pct"] == pytest.approx(2.5)
    o = e2e.summarise("tiny", cfg, base.replace(scoring_group_bytes=0), results, parts)["pilot_overhead"]
    assert o["parts_ms"]["scoring"] == 4.0 and o["total_pct"] == pytest.approx(5.0)
    o = e2e.summarise("tiny", cfg, base.replace(scoring_group_bytes=1 << 20), results, parts)["pilot_overhead"]
    assert o["parts_ms"]["scoring"] == 1.0 and o["total_pct_vs_sparse_eager"] == pytest.approx(1.0)


def test_e2e_switches_the_clean_kv_cache_both_ways(tmp_path, capsys):
    e2e = _load(ROOT / "bench" / "e2e.py", "bench_e2e_cache")
    rows = {}
    for flag in ("--clean-kv-cache", "--no-clean-kv-cache"):
        out = tmp_path / f"{flag}.json"
        assert e2e.main(["--device", "cpu", "--presets", "tiny", "--backends", "eager", "--runs", "1",
                         "--warmup", "0", flag, "--json", str(out)]) == 0
        rows[flag] = json.loads(out.read_text())["presets"][0]
    on, off = rows["--clean-kv-cache"], rows["--no-clean-kv-cache"]
    assert on["cache_clean_kv"] is True and off["cache_clean_kv"] is False
    assert on["flops_pct"] < off["flops_pct"]  # the cache takes per-step work away from both policies, dense's more
    with pytest.raises(SystemExit) as exc:
        e2e.main(["--device", "cpu", "--presets", "tiny", "--clean-kv-cache", "--no-clean-kv-cache"])
    assert exc.value.code == 2 and "not allowed with argument" in capsys.readouterr().err


def test_e2e_memory_windows_see_no_earlier_variants_chunk(monkeypatch):
    # A variant's peak must count its own chunks only: a chunk result left
    # alive from the variant before would sit inside the next window.
    import gc

    from sparse_wam_rt.pilot.engine import ChunkResult
    e2e = _load(ROOT / "bench" / "e2e.py", "bench_e2e_windows")
    live_at_window = []
    window = e2e._memory_window

    def counting_window(device):
        gc.collect()
        live_at_window.append(sum(isinstance(o, ChunkResult) for o in gc.get_objects()))
        return window(device)
    monkeypatch.setattr(e2e, "_memory_window", counting_window)
    assert e2e.main(["--device", "cpu", "--presets", "tiny", "--backends", "eager",
                     "--runs", "1", "--warmup", "1"]) == 0
    assert live_at_window == [0, 0]


@pytest.mark.skipif(__import__("torch").cuda.is_available(), reason="checks the no-GPU message")
@pytest.mark.parametrize("script", ["profile_kernels.py", "memory_report.py", "profile_forward.py"])
def test_gpu_diagnostics_say_they_need_a_gpu(script, capsys):
    mod = _load(ROOT / "scripts" / script, script.removesuffix(".py"))
    assert mod.main([]) == 2
    assert "needs a CUDA device" in capsys.readouterr().err


def test_profile_kernels_shapes_per_op():
    pk = _load(ROOT / "scripts" / "profile_kernels.py", "profile_kernels")
    assert set(pk.shapes_of("scoring")) == {"edge", "nano", "fastwam", "large"}
    assert set(pk.shapes_of("selection")) == {"edge", "nano", "fastwam"}  # "large" has no L, Kc, Ks


def test_profile_forward_sorts_kernels_by_kind():
    pf = _load(ROOT / "scripts" / "profile_forward.py", "profile_forward")
    assert pf.kernel_kind("sm90_xmma_gemm_bf16bf16_bf16f32") == "gemm"
    assert pf.kernel_kind("nvjet_tst_128x64_64x8_2x1_v_bz_TNT") == "gemm"
    assert pf.kernel_kind("void pytorch_flash::flash_fwd_kernel<Flash_fwd_kernel_traits>") == "attention"
    assert pf.kernel_kind("void sparse_wam_rt::cuda::pack_kernel<uint4, long>") == "sparse_wam_rt"
    assert pf.kernel_kind("void at::native::vectorized_elementwise_kernel<4>") == "other"


def test_count_ops_sees_pilots_ops_only_in_the_sparse_chunk(capsys):
    co = _load(ROOT / "scripts" / "count_ops.py", "count_ops")
    counts = co.count_chunk_ops("tiny", layers=2)
    own = {"action_future_scores", "select_tokens", "pack_tokens", "scatter_merge_"}
    assert not own & set(counts["dense"])
    assert own <= set(counts["sparse"])
    # A chunk of 4 steps over 2 layers: one linear per projection at least, every step.
    assert counts["dense"]["linear"] >= 4 * 2 * 3
    assert co.main(["--preset", "tiny", "--layers", "2", "--top", "3"]) == 0
    out = capsys.readouterr().out
    assert "tiny (2 layers, 4 steps) dense chunk:" in out and "sparse chunk:" in out


def test_memory_report_rebuilds_the_peak_from_an_allocator_trace():
    mr = _load(ROOT / "scripts" / "memory_report.py", "memory_report")

    def frames(name):
        return [{"filename": f"/x/sparse_wam_rt/pilot/{name}.py", "line": 7, "name": name}]

    live = {0x100: (1000, "weights")}
    events = [
        {"action": "alloc", "addr": 0x200, "size": 300, "frames": frames("a")},
        {"action": "alloc", "addr": 0x300, "size": 500, "frames": frames("b")},  # peak: 1800
        {"action": "free_requested", "addr": 0x300, "size": 500},
        {"action": "free_completed", "addr": 0x300, "size": 500},  # no change to allocated bytes
        {"action": "segment_alloc", "addr": 0x900, "size": 4096},
        {"action": "alloc", "addr": 0x400, "size": 400, "frames": frames("c")},  # 1700, below the peak
        {"action": "free_requested", "addr": 0x100, "size": 1000},  # a block from before the trace
    ]
    got = mr.peak_from_trace(live, events)
    assert got["peak"] == 1800
    assert got["setter"] == "pilot/b.py:7 b"
    assert dict(got["sites"]) == {"weights": 1000, "pilot/a.py:7 a": 300, "pilot/b.py:7 b": 500}
    assert live == {0x100: (1000, "weights")}  # left as it was
    # No allocation above the starting level: the peak is the start.
    start = mr.peak_from_trace(live, events[6:])
    assert start["peak"] == 1000 and start["setter"] == "(before the trace)"
    assert dict(start["sites"]) == {"weights": 1000}


def test_pilot_chunk_work_scores_grouped_layers_alike(kernels, monkeypatch):
    """The per-chunk Pilot work of the kernel benchmark (timed on a GPU only)
    runs on the CPU at a small shape, and scoring its layers in groups (what
    --scoring-group-bytes times) selects the same tokens with fewer launches."""
    import torch

    c = dict(Nh=4, Nkv=2, d=16, F=2, Ns=24, L=5, B=1, H=8, Kc=5, Ks=3, T=3)
    work, profiler, layers = kernels.pilot_chunk_work(c, torch.device("cpu"))
    batches = []
    real = kernels.swr.action_future_scores
    monkeypatch.setattr(kernels.swr.ops, "action_future_scores",
                        lambda q, *a, **kw: batches.append(q.shape[0]) or real(q, *a, **kw))
    per_layer = work()
    assert batches == [1] * 5
    layer_bytes = layers[0][1].numel() * layers[0][1].element_size()
    profiler.group_bytes = 2 * layer_bytes
    batches.clear()
    grouped = work()
    assert batches == [2, 2, 1]
    assert per_layer.shape == (1, 2, 8) and torch.equal(grouped, per_layer)


@pytest.mark.parametrize("argv, message", [
    (["--backends", "foo"], "--backends: expected a comma-separated subset of"),
    (["--device", "cpu", "--backends", "graphs,compile+graphs"], "every one needs CUDA graphs, which need a GPU"),
    (["--presets", "tiny,nope"], "--presets: unknown ['nope']; known:"),
    (["--presets", ","], "--presets: none given"),
    (["--device", "foo"], "--device: expected cpu, cuda or cuda:N, got 'foo'"),
    (["--device", "cpu", "--json", "/nonexistent/e2e.json"], "the folder /nonexistent does not exist"),
    (["--device", "cpu", "--json", "/tmp/"], "--json /tmp/: is a folder; expected a file path"),
])
def test_e2e_rejects_bad_arguments_before_running(argv, message, capsys):
    e2e = _load(ROOT / "bench" / "e2e.py", "bench_e2e")
    with pytest.raises(SystemExit) as exc:
        e2e.main(["--presets", "tiny", *argv] if "--presets" not in argv else argv)
    assert exc.value.code == 2
    assert message in capsys.readouterr().err


def test_e2e_refuses_a_preset_too_big_for_the_host_before_building_it(capsys, monkeypatch):
    from sparse_wam_rt import cli

    e2e = _load(ROOT / "bench" / "e2e.py", "bench_e2e_memory")
    monkeypatch.setattr(cli, "_physical_memory", lambda: 4 << 30)
    monkeypatch.setattr(e2e, "build_model", lambda *a, **k: (_ for _ in ()).throw(AssertionError("built a model")))
    with pytest.raises(SystemExit) as exc:
        e2e.main(["--device", "cpu", "--presets", "tiny,cosmos3-edge", "--backends", "eager"])
    err = capsys.readouterr().err
    assert exc.value.code == 2
    assert "--presets cosmos3-edge: its" in err and "this machine has 4.0 GiB: use --device cuda, or --presets tiny" in err


def test_kernels_rejects_an_unwritable_json_and_a_cpu_only_chunk_section(kernels, capsys):
    for argv, message in ((["--json", "/nonexistent/k.json"], "the folder /nonexistent does not exist"),
                          (["--json", "/tmp"], "--json /tmp: is a folder"),
                          (["--sections", "chunk"], "--sections chunk needs --device cuda")):
        with pytest.raises(SystemExit) as exc:
            kernels.main(["--device", "cpu", *argv])
        assert exc.value.code == 2 and message in capsys.readouterr().err
    with pytest.raises(SystemExit) as exc:
        kernels.main(["--device", "tpu"])
    assert exc.value.code == 2 and "--device: expected cpu, cuda or cuda:N, got 'tpu'" in capsys.readouterr().err


def test_kernels_on_the_cpu_says_what_it_leaves_out(kernels, capsys):
    assert kernels.main(["--device", "cpu", "--quick", "--sections", "selection", "--profile"]) == 0
    captured = capsys.readouterr()
    assert "--profile: left out on the CPU" in captured.err
    assert "per chunk" not in captured.out  # no empty per-chunk table
    assert "perf_counter median" in captured.out and "do_bench" not in captured.out


def test_kernel_bench_chunk_shapes_are_their_models_shapes(kernels):
    """Each chunk shape of the kernel benchmark reads Pilot's work against its
    preset model's dense step: the two must have the same heads, frames,
    tokens, layers, budgets and steps, and the model's guidance branches at
    batch 1 must make the shape's batch."""
    from sparse_wam_rt import SparseConfig
    from sparse_wam_rt.models import get_preset

    for name, c in kernels.PRESETS.items():
        cfg, sparse = get_preset(c["model"]), SparseConfig.for_preset(c["model"])
        model = dict(Nh=cfg.num_heads, Nkv=cfg.num_kv_heads, d=cfg.head_dim, F=cfg.future_frames,
                     Ns=cfg.tokens_per_frame, L=cfg.num_layers, H=cfg.action_horizon, Kc=sparse.core,
                     Ks=sparse.anchors, T=cfg.num_steps, B=2 if cfg.guidance_scale != 1.0 else 1)
        assert {k: c[k] for k in model} == model, name


def test_model_forward_is_the_dense_chunks_first_step(kernels):
    """The kernel benchmark's dense forward of a preset model (timed on a GPU
    only) is the dense baseline's step: on the CPU, at the tiny preset, it
    gives the first step's velocities of a dense chunk on the same inputs."""
    import torch

    from sparse_wam_rt import SparseConfig, enable
    from sparse_wam_rt.models import build_model, example_inputs, get_preset

    cpu = torch.device("cpu")
    cfg = get_preset("tiny")
    policy = enable(build_model(cfg, seed=0, device=cpu, dtype=torch.bfloat16),
                    SparseConfig.for_preset("tiny", backend="eager"))
    branches = policy.engine.sampler.branches
    fn, tokens = kernels.model_forward(dict(model="tiny", B=branches), cpu)
    assert tokens == policy.engine.layout.query_total
    with torch.inference_mode():
        v_future, v_action = fn()
        inputs = example_inputs(cfg, 1, generator=torch.Generator().manual_seed(1), device=cpu)
        noise = policy.engine.initial_noise(1, torch.Generator().manual_seed(2))
        first = policy.engine.run_chunk(inputs, noise, mode="dense", trace=True).records[0]
    assert v_future.shape == (1, cfg.future_frames * cfg.tokens_per_frame, policy.engine.channels)
    assert torch.equal(v_future, first.v_future) and torch.equal(v_action, first.v_action)
    assert not torch.equal(v_future, torch.zeros_like(v_future))
    with pytest.raises(ValueError, match=r"guidance branch\(es\) at batch 1, the chunk shape has B"):
        kernels.model_forward(dict(model="tiny", B=3 - branches), cpu)


def test_pilot_share_target_reads_the_scoring_the_engine_runs(kernels):
    """With the default --scoring-group-bytes the grouped reading is the
    engine's own (CUDA graphs): the target reads it, naming the per-layer one
    beside; with another budget, or none measured, it reads one launch per layer."""
    e = dict(preset="fastwam", model="fastwam-joint", pct_dense_timing="graph vs graph", pct_dense=1.96,
             grouped_pct_dense=1.06, stack_pct_dense=4.83, stack_grouped_pct_dense=2.63)
    value, detail = kernels.engine_share(dict(e, kernels=53, grouped_kernels=43), True)
    assert value == 1.06 and "grouped as the engine does" in detail and "1.96 %" in detail and "2.63 %" in detail
    value, detail = kernels.engine_share(dict(e, kernels=39, grouped_kernels=39), True)
    assert value == 1.06 and "no layer small enough to group" in detail
    for entry, engine_grouping in ((e, False), (dict(e, grouped_pct_dense=None), True)):
        value, detail = kernels.engine_share(entry, engine_grouping)
        assert value == 1.96 and "one scoring launch per layer" in detail and "4.83 %" in detail


def test_dense_reading_pairs_graph_with_graph(kernels):
    """Pilot's chunk share: graph replay against graph replay where both
    exist, else Pilot's best against the eager forward; every key prefixed."""
    # Pilot's eager run is its best here, so pairing graph with graph is visible.
    work = dict(eager_us=150.0, graph_us=200.0, best_us=150.0, floor_us=50.0, grouped_us=100.0)
    r = kernels.dense_reading("stack_", (20000.0, 10000.0), 326, work)
    assert set(r) == {"stack_" + k for k in kernels.DENSE_READING_KEYS}
    assert r["stack_pct_dense"] == pytest.approx(2.0) and r["stack_pct_dense_timing"] == "graph vs graph"
    assert r["stack_floor_pct_dense"] == pytest.approx(0.5) and r["stack_grouped_pct_dense"] == pytest.approx(1.0)
    assert r["stack_pct_dense_eager"] == pytest.approx(0.75) and r["stack_tokens"] == 326
    unpaired = kernels.dense_reading("", (20000.0, None), 326, dict(work, graph_us=None))
    assert unpaired["dense_us"] == 20000.0 and unpaired["pct_dense"] == pytest.approx(0.75)
    assert unpaired["pct_dense_timing"] == "min(eager, graph) vs eager"
    assert all(v is None for v in kernels.dense_reading("").values())
