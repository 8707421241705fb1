"""Execution backends of the engine: eager, torch.compile, CUDA graphs.

CPU: backend selection and validation, one recorded executor per step shape
reused across chunks, and a torch.compile(fullgraph=True) sparse chunk of the
tiny preset matching eager. GPU: graph replay and compiled graphs matching
eager sparse inference.
"""

import gc
import weakref

import pytest
import torch
from torch.utils import _pytree as pytree

from sparse_wam_rt.models import build_model
from sparse_wam_rt.models.wam import WAMInputs
from sparse_wam_rt.pilot import SamplerConfig, SparseConfig, enable

from pilot_helpers import inputs_and_noise, make_policy, rel_err, take_the_graphs_path_on_the_cpu


def test_backend_is_validated_and_auto_resolves_per_device():
    with pytest.raises(ValueError, match="SparseConfig.backend must be one of"):
        SparseConfig(core=4, anchors=2, backend="turbo")
    assert make_policy("tiny").engine.backend == "eager"  # auto on the CPU
    policy = make_policy("tiny", backend="graphs")  # fine until it runs: the model may move to a GPU
    conditions, noise = inputs_and_noise(policy, batch=1)
    with pytest.raises(ValueError, match="backend 'graphs' needs a CUDA device, got cpu"):
        policy.sample(conditions, noise=noise)


def test_one_executor_per_step_shape_reused_across_chunks():
    policy = make_policy("tiny", backend="eager")
    conditions, noise = inputs_and_noise(policy, batch=2)
    first = policy.sample(conditions, noise=noise)
    second = policy.sample(conditions, noise=noise)
    runners = policy.engine.runners
    assert runners["sparse"].recorded == 1 and runners["full"].recorded == 1 and "dense" not in runners
    assert torch.equal(first.actions, second.actions)
    # A new batch size is a new shape: a second executor, not a silent reuse.
    conditions1, noise1 = inputs_and_noise(policy, batch=1, seed=3)
    policy.sample(conditions1, noise=noise1)
    assert runners["sparse"].recorded == 2
    policy.sample_dense(conditions, noise=noise)
    assert runners["dense"].recorded == 1


@pytest.mark.parametrize("path", ["eager", "graphs-on-cpu"])
@pytest.mark.parametrize("mode", ["sparse", "dense"])
def test_executors_keep_no_chunk_tensors_alive(monkeypatch, mode, path):
    # A runner keeps its first step's executor for the policy's life; that
    # executor must not keep the first chunk's context or packed context
    # (nor, on the graphs path, the context step its conditions or context).
    policy = make_policy("tiny", backend="eager")
    engine = policy.engine
    if path == "graphs-on-cpu":
        take_the_graphs_path_on_the_cpu(monkeypatch)
    chunk_tensors = []  # per chunk: weak references to its context and packed context tensors
    prepare, build = engine.adapter.prepare, engine.build_sparse_step

    def recording_prepare(*args, **kwargs):
        ctx = prepare(*args, **kwargs)
        leaves = [t.data for t in ctx.tokens.values()] + list(ctx.extras.values())
        chunk_tensors.append([weakref.ref(t) for t in pytree.tree_leaves(leaves)
                              if isinstance(t, torch.Tensor)])
        return ctx

    def recording_build(ctx, selection):
        step = build(ctx, selection)
        chunk_tensors[-1] += [weakref.ref(t) for t in (step.plan.selection, *step.context_tensors())]
        return step

    monkeypatch.setattr(engine.adapter, "prepare", recording_prepare)
    monkeypatch.setattr(engine, "build_sparse_step", recording_build)
    sample = policy.sample if mode == "sparse" else policy.sample_dense
    first_conditions, first_noise = inputs_and_noise(policy, batch=1, seed=1)
    conditions, noise = inputs_and_noise(policy, batch=1, seed=2)
    sample(first_conditions, noise=first_noise)
    second = sample(conditions, noise=noise)
    gc.collect()
    first, later = chunk_tensors
    if path == "graphs-on-cpu":
        assert engine.runners["context"].recorded == 1
    assert len(first) >= (4 if mode == "sparse" else 2)
    # Only tensors every chunk shares (the model's cached rotary table) outlive their chunk.
    shared = {id(ref()) for ref in later if ref() is not None}
    leaked = [tuple(ref().shape) for ref in first if ref() is not None and id(ref()) not in shared]
    assert not leaked, f"tensors of the first chunk still alive, shapes {leaked}"
    # The executor built in the first chunk ran the second chunk's own tensors.
    fresh = make_policy("tiny", backend="eager")
    want = fresh.sample(conditions, noise=noise) if mode == "sparse" else fresh.sample_dense(conditions, noise=noise)
    assert torch.equal(second.actions, want.actions)


def with_a_gain_in_the_context(monkeypatch, policy, gain):
    """The adapter's context carries ``gain["value"]``, a float in its extras,
    and its forward scales the action velocity by it."""
    adapter = policy.engine.adapter
    prepare, forward = adapter.prepare, adapter.forward

    def prepare_with_gain(*args, **kwargs):
        ctx = prepare(*args, **kwargs)
        ctx.extras = {**ctx.extras, "gain": gain["value"]}
        return ctx

    def forward_with_gain(context, *args):
        v_future, v_action = forward(context, *args)
        return v_future, v_action * context.extras["gain"]

    monkeypatch.setattr(adapter, "prepare", prepare_with_gain)
    monkeypatch.setattr(adapter, "forward", forward_with_gain)


@pytest.mark.parametrize("path", ["eager", "graphs-on-cpu"])
@pytest.mark.parametrize("mode", ["sparse", "dense"])
def test_a_context_value_that_is_not_a_tensor_is_never_stale(monkeypatch, mode, path):
    # A value of the context that is not a tensor, changed between chunks: an
    # eager runner runs each chunk with its own; a recorded (or compiled)
    # executor has the first chunk's baked in, so it refuses, naming the value.
    policy = make_policy("tiny", backend="eager")
    gain = {"value": 1.0}
    with_a_gain_in_the_context(monkeypatch, policy, gain)
    if path == "graphs-on-cpu":
        take_the_graphs_path_on_the_cpu(monkeypatch)
        monkeypatch.setattr(type(policy.engine.adapter), "capturable_prepare", False)
    sample = policy.sample if mode == "sparse" else policy.sample_dense
    conditions, noise = inputs_and_noise(policy, batch=1)
    first = sample(conditions, noise=noise)
    assert torch.equal(sample(conditions, noise=noise).actions, first.actions)  # unchanged: reused
    gain["value"] = 2.0
    if path == "graphs-on-cpu":
        with pytest.raises(ValueError, match=r"context\.extras\['gain'\]: 1\.0 -> 2\.0\).*as tensors"):
            sample(conditions, noise=noise)
        return
    second = sample(conditions, noise=noise)
    fresh = make_policy("tiny", backend="eager")
    with_a_gain_in_the_context(monkeypatch, fresh, gain)
    want = fresh.sample(conditions, noise=noise) if mode == "sparse" else fresh.sample_dense(conditions, noise=noise)
    assert not torch.equal(second.actions, first.actions)
    assert torch.equal(second.actions, want.actions) and torch.equal(second.future_latents, want.future_latents)
    assert all(r.recorded == 1 for r in policy.engine.runners.values())  # replaced, not piled up


@pytest.mark.parametrize("mode", ["sparse", "dense"])
def test_the_graphs_path_replays_prepare_and_matches_eager_chunks(monkeypatch, mode):
    """On the graphs path the chunk's context comes from the context runner:
    one executor per condition shape, reused across chunks, prepare() run on
    its static copies of the conditions; chunks match eager ones, including
    after the conditions change and for another batch size."""
    from sparse_wam_rt.pilot.engine import ContextStep

    policy = make_policy("tiny", backend="eager")
    sample = policy.sample if mode == "sparse" else policy.sample_dense
    cases = [inputs_and_noise(policy, batch=b, seed=s) for b, s in ((2, 0), (2, 1), (1, 2), (2, 0))]
    want = [sample(c, noise=n) for c, n in cases]
    take_the_graphs_path_on_the_cpu(monkeypatch)
    engine = policy.engine
    prepared = []
    prepare = engine.adapter.prepare
    # What prepare() was given, at the time (on the graphs path, static buffers rewritten per chunk).
    monkeypatch.setattr(engine.adapter, "prepare",
                        lambda c, **kw: prepared.append((c.observation, c.observation.clone())) or prepare(c, **kw))
    got = [sample(c, noise=n) for c, n in cases]
    for g, w in zip(got, want):
        assert torch.equal(g.actions, w.actions) and torch.equal(g.future_latents, w.future_latents)
        if mode == "sparse":
            assert torch.equal(g.selection, w.selection)
    assert isinstance(engine._context_step, ContextStep) and engine.runners["context"].recorded == 2
    assert len(prepared) == len(cases)
    # prepare() read the runner's static copies of the conditions, not the caller's tensors.
    for (given, values), (c, _) in zip(prepared, cases):
        assert given is not c.observation and torch.equal(values, c.observation)
    # An adapter that does not declare prepare capturable is prepared eagerly.
    monkeypatch.setattr(type(engine.adapter), "capturable_prepare", False)
    prepared.clear()
    again = sample(*cases[0][:1], noise=cases[0][1])
    assert prepared[0][0] is cases[0][0].observation and torch.equal(again.actions, want[0].actions)
    assert engine.runners["context"].recorded == 2


def test_a_prepare_that_cannot_be_recorded_names_capturable_prepare(monkeypatch):
    from sparse_wam_rt.pilot.engine import StepRunner

    policy = make_policy("tiny", backend="eager")
    take_the_graphs_path_on_the_cpu(monkeypatch)
    real_call = StepRunner.__call__

    def capture_fails(self, step, inputs):
        if type(step).__name__ == "ContextStep":
            raise RuntimeError("operation not permitted when stream is capturing")
        return real_call(self, step, inputs)

    monkeypatch.setattr(StepRunner, "__call__", capture_fails)
    conditions, noise = inputs_and_noise(policy, batch=1)
    with pytest.raises(RuntimeError, match=r"JointWAMAdapter.prepare\(\) failed to be recorded as a CUDA graph "
                                           r"\(RuntimeError: operation not permitted.*set it to False"):
        policy.sample(conditions, noise=noise)
    # A failure replaying a recorded prepare is not a capture problem: it propagates as it is.
    monkeypatch.setattr(StepRunner, "__call__", real_call)
    policy.sample(conditions, noise=noise)

    def replay_fails(self, step, inputs):
        if type(step).__name__ == "ContextStep":
            raise ValueError("input 0 must be (1, 96, 16)")
        return real_call(self, step, inputs)

    monkeypatch.setattr(StepRunner, "__call__", replay_fails)
    with pytest.raises(ValueError, match=r"^input 0 must be"):
        policy.sample(conditions, noise=noise)
    # Nor is a device no graph can be recorded on: its own error, not prepare()'s remedy.
    from sparse_wam_rt.pilot.graphs import CaptureDeviceError

    def wrong_device(self, step, inputs):
        if type(step).__name__ == "ContextStep":
            raise CaptureDeviceError("StaticStep(capture=True): the step's tensors are on cuda:1")
        return real_call(self, step, inputs)

    policy.engine.reset()  # the context is recorded anew, as on a fresh device
    monkeypatch.setattr(StepRunner, "__call__", wrong_device)
    with pytest.raises(CaptureDeviceError, match=r"^StaticStep\(capture=True\): the step's tensors are on cuda:1$"):
        policy.sample(conditions, noise=noise)


def test_context_step_errors_name_the_problem():
    from sparse_wam_rt.pilot.engine import ContextStep

    policy = make_policy("tiny", backend="eager")
    step = ContextStep(policy.adapter, unconditional=True)
    with pytest.raises(ValueError, match=r"conditions \(dict\) hold no tensor"):
        step.inputs({"text": None})
    with pytest.raises(TypeError, match=r"conditions\.observation\[0\]: a object is neither a tensor"):
        step.inputs(WAMInputs([object()]))
    conditions, _ = inputs_and_noise(policy, batch=1)
    step.fn(*step.inputs(conditions))
    # prepare() returning another structure for conditions of the same shapes is an error.
    real = policy.adapter.prepare

    def odd_prepare(c, **kw):
        ctx = real(c, **kw)
        return type(ctx)(tokens=ctx.tokens, extras={**ctx.extras, "more": None}, batch=ctx.batch)

    step.adapter = type("OddAdapter", (), {"prepare": staticmethod(odd_prepare), "device": policy.adapter.device})()
    with pytest.raises(ValueError, match=r"OddAdapter.prepare\(\) returned a context of another structure"):
        step.fn(*step.inputs(conditions))


@pytest.mark.parametrize("scoring_group_bytes", [0, 1 << 30])
def test_compiled_sparse_chunk_matches_eager_on_cpu(scoring_group_bytes):
    from torch._dynamo.utils import counters

    torch._dynamo.reset()
    counters.clear()
    eager = make_policy("tiny", backend="eager", num_steps=3)
    compiled = make_policy("tiny", backend="compile", num_steps=3, scoring_group_bytes=scoring_group_bytes)
    conditions, noise = inputs_and_noise(eager, batch=1)
    want = eager.sample(conditions, noise=noise)
    assert not counters["stats"]["unique_graphs"]
    got = compiled.sample(conditions, noise=noise)
    assert counters["stats"]["unique_graphs"] >= 2  # the full and the sparse step were traced, not run eagerly
    assert torch.equal(got.selection, want.selection)
    assert rel_err(got.actions, want.actions) < 1e-5
    assert rel_err(got.future_latents, want.future_latents) < 1e-5
    # The compiled step is reused by the next chunk: no recompilation.
    again = compiled.sample(conditions, noise=noise)
    assert torch.equal(again.actions, got.actions)
    assert compiled.engine.runners["sparse"].recorded == 1


@pytest.mark.parametrize("fallback, error", [(True, "unsupported"), (False, "unsupported"), (True, "capture device")])
def test_a_step_that_fails_to_compile_falls_back_only_under_auto(monkeypatch, fallback, error):
    """backend="auto" on a GPU means compile+graphs with graphs alone for a step
    that does not compile; an explicitly chosen compile backend raises, and so
    does a graph that cannot be captured on this device under any backend."""
    from sparse_wam_rt.pilot import engine as engine_module
    from sparse_wam_rt.pilot.engine import StepRunner
    from sparse_wam_rt.pilot.graphs import CaptureDeviceError

    failure = (torch._dynamo.exc.Unsupported("stand-in for a graph break") if error == "unsupported"
               else CaptureDeviceError("stand-in for a capture on the wrong device"))

    def broken_compile(fn):
        def run(*args):
            raise failure
        return run

    monkeypatch.setattr(engine_module, "compile_step", broken_compile)
    policy = make_policy("tiny", backend="eager")
    engine = policy.engine
    conditions, noise = inputs_and_noise(policy, batch=1)
    chunk = policy.sample(conditions, noise=noise)
    with torch.inference_mode():
        ctx = engine.adapter.prepare(conditions, unconditional=engine.sampler.branches == 2)
        step = engine.build_sparse_step(ctx, chunk.selection)
        cached = torch.randn_like(noise[0])
        inputs = step.inputs(noise[0], noise[1], engine.sigmas("cpu")[1], cached)
        want = step.fn(*step.inputs(noise[0], noise[1], engine.sigmas("cpu")[1], cached.clone()))
        runner = StepRunner("compile", fallback=fallback)
        if not fallback or error != "unsupported":
            with pytest.raises(type(failure), match="stand-in"):
                runner(step, inputs)
            assert not runner.fell_back
            return
        with pytest.warns(RuntimeWarning, match="torch.compile failed for the SparseStep .*running it with eager"):
            got = runner(step, inputs)
        assert all(torch.equal(g, w) for g, w in zip(got, want))
        assert "SparseStep" in runner.fell_back and runner.recorded == 1
        runner(step, inputs)  # the uncompiled executor is kept: no second warning, no retry
        assert runner.recorded == 1


@pytest.mark.parametrize("backend", ["compile", "compile+graphs", "eager", "graphs"])
def test_compiled_runners_settle_the_flash_gqa_question_before_tracing(monkeypatch, backend):
    """Traced code cannot try the flash op's GQA form, so a runner that
    compiles asks profiling to settle it eagerly, on the step's device, before
    it compiles; runners that do not compile leave it to the eager call."""
    from sparse_wam_rt.pilot import engine as engine_module
    from sparse_wam_rt.pilot.engine import StepRunner

    probed = []
    monkeypatch.setattr(engine_module, "probe_flash_native_gqa", lambda device: probed.append(device))
    monkeypatch.setattr(engine_module, "compile_step", lambda fn: fn)  # what is checked is the probe call, not the trace
    policy = make_policy("tiny", backend="eager")
    conditions, noise = inputs_and_noise(policy, batch=1)
    engine = policy.engine
    chunk = policy.sample(conditions, noise=noise)
    with torch.inference_mode():
        ctx = engine.adapter.prepare(conditions, unconditional=engine.sampler.branches == 2)
        step = engine.build_sparse_step(ctx, chunk.selection)
        inputs = step.inputs(noise[0], noise[1], engine.sigmas("cpu")[1], torch.randn_like(noise[0]))
        StepRunner(backend)(step, inputs)
    assert probed == ([torch.device("cpu")] if "compile" in backend else [])


def test_the_flash_gqa_probe_tries_nothing_off_cuda(monkeypatch):
    from sparse_wam_rt.pilot import profiling

    def no_flash(*args):
        raise AssertionError("the flash op was tried off CUDA")

    monkeypatch.setattr(profiling, "_flash_with_lse", no_flash)
    monkeypatch.setattr(profiling, "_flash_native_gqa", None)
    assert profiling.probe_flash_native_gqa("cpu") is None
    assert profiling.probe_flash_native_gqa(torch.device("cpu")) is None
    assert profiling._flash_native_gqa is None


def test_auto_backend_asks_the_runners_for_fallback():
    policy = make_policy("tiny")  # auto
    conditions, noise = inputs_and_noise(policy, batch=1)
    policy.sample(conditions, noise=noise)
    assert all(r.fallback for r in policy.engine.runners.values())
    explicit = make_policy("tiny", backend="eager")
    explicit.sample(conditions, noise=noise)
    assert not any(r.fallback for r in explicit.engine.runners.values())


def _cuda_policy_and_inputs(name="fastwam-joint", **config):
    policy = make_policy(name, backend="eager", **config)
    policy.model.cuda()
    conditions, noise = inputs_and_noise(policy, batch=2)
    conditions = WAMInputs(conditions.observation.cuda(),
                           None if conditions.text is None else conditions.text.cuda())
    return policy, conditions, tuple(n.cuda() for n in noise)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
@pytest.mark.parametrize("kind", ["full", "full-selecting", "sparse", "dense"])
@pytest.mark.parametrize("backend", ["graphs", "compile+graphs"])
def test_cuda_graph_step_replay_matches_eager_step(backend, kind):
    """One step of each kind on fixed inputs: the recorded step (replayed with
    fresh per-step inputs) computes what the eager step function does."""
    from torch._dynamo.utils import counters

    from sparse_wam_rt.pilot.engine import DenseStep, ProfiledStep, StepRunner

    torch._dynamo.reset()
    counters.clear()
    policy, conditions, noise = _cuda_policy_and_inputs()
    engine = policy.engine
    with torch.inference_mode():
        selection = policy.sample(conditions, noise=noise).selection
        ctx = engine.adapter.prepare(conditions, unconditional=engine.sampler.branches == 2)
        if kind == "sparse":
            step = engine.build_sparse_step(ctx, selection)
        elif kind == "full":
            step = ProfiledStep(engine.adapter, ctx, engine.dense_attention, engine.sampler,
                                engine.spec.num_layers, noise[0].shape[0])
        elif kind == "full-selecting":  # what a sparse chunk records: the selection made in the graph
            step = ProfiledStep(engine.adapter, ctx, engine.dense_attention, engine.sampler,
                                engine.spec.num_layers, noise[0].shape[0], select=engine.select, keep_scores=False)
        else:
            step = DenseStep(engine.adapter, ctx, engine.dense_attention, engine.sampler)
        runner = StepRunner(backend, pool=engine.graph_pool)
        g = torch.Generator(device="cuda").manual_seed(7)
        for k in (1, 2, 3):
            x_f = torch.randn(noise[0].shape, device="cuda", generator=g)
            x_a = torch.randn(noise[1].shape, device="cuda", generator=g)
            extra = {"sparse": [torch.randn(noise[0].shape, device="cuda", generator=g)],
                     "full": [engine.alpha("cuda")], "full-selecting": [engine.alpha("cuda")], "dense": []}[kind]
            sigma = engine.sigmas("cuda")[k]
            # fn merges a sparse step's velocity into its cache in place: its own
            # copy, so that the runner's merge is checked against an untouched cache.
            want = step.fn(*step.inputs(x_f, x_a, sigma, *[t.clone() for t in extra]))
            got = runner(step, step.inputs(x_f, x_a, sigma, *extra))
            assert len(got) == len(want)
            for w, o in zip(want, got):
                assert torch.equal(o, w) if w.dtype == torch.int64 else rel_err(o, w) < 1e-5
    assert runner.recorded == 1
    (run,) = runner._executors.values()  # a recorded graph, replayed at every call
    assert run.captured and run.pool is not None and run.replays == 3
    if "compile" in backend:
        assert counters["stats"]["unique_graphs"] >= 1  # traced, not run eagerly


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
@pytest.mark.parametrize("name, model", [
    ("fastwam-joint", None),  # its preset caches the observation's K/V (block mask)
    ("cosmos3-edge", {"cache_clean_kv": True}),  # full attention: the text prefix cached, guidance on
])
@pytest.mark.parametrize("backend", ["graphs", "compile+graphs"])
def test_cuda_graph_backends_match_eager_chunks(backend, name, model):
    """Whole chunks on one model: a backend's chunks (the second replays the
    graph recorded by the first) match eager Sparse-WAM, on the scaled
    FastWAM and on a scaled Cosmos Edge whose text prefix is cached."""
    torch._dynamo.reset()
    policy, conditions, noise = _cuda_policy_and_inputs(name, model=model)
    assert policy.model.config.cached_segments == {"fastwam-joint": ("obs",), "cosmos3-edge": ("text",)}[name]
    other = WAMInputs(torch.randn_like(conditions.observation), torch.randn_like(conditions.text))
    wants = [policy.sample(c, noise=noise) for c in (conditions, other)]
    policy.engine.config = policy.engine.config.replace(backend=backend)
    # The second chunk replays every graph, the context's with new conditions.
    for c, want in zip((conditions, other, conditions), wants + wants[:1]):
        got = policy.sample(c, noise=noise)
        # The full step runs the same kernels (graphs) or a compiled float32
        # copy of them on the same model and inputs: the same selection.
        assert torch.equal(got.selection, want.selection)
        assert rel_err(got.actions, want.actions) < 1e-4
        assert rel_err(got.future_latents, want.future_latents) < 1e-4
    runners = policy.engine.runners
    assert runners["sparse"].recorded == 1 and runners["full"].recorded == 1
    assert runners["context"].recorded == 1
    # Every graph records into the engine's one memory pool.
    pools = {run.pool for r in (runners["sparse"], runners["full"], runners["context"])
             for run in r._executors.values()}
    assert pools == {policy.engine.graph_pool()}
    # The steps' graphs read the context graph's outputs in place: no static copy of the context.
    (context,) = runners["context"]._executors.values()
    context_outputs = {id(t) for t in context._outputs}
    (full,), (sparse,) = (list(r._executors.values()) for r in (runners["full"], runners["sparse"]))
    full_ctx = full.static_inputs()[4:]  # after x_future, x_action, sigma, alpha
    sparse_ctx = sparse.static_inputs()[-len(full_ctx):]  # after the per-step inputs and indices
    assert {id(t) for t in full_ctx} == {id(t) for t in sparse_ctx} == context_outputs
    # The sparse graph reads the full graph's velocity (its cache) in place and
    # shares its latent input buffer: no second copy of either.
    assert sparse.static_inputs()[3] is full._outputs[0]
    assert sparse.static_inputs()[0] is full.static_inputs()[0]
    # It merges into that cache in place: its velocity output is the same buffer.
    assert sparse._outputs[0] is full._outputs[0]


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
def test_cuda_graphs_with_a_refresh_step_match_eager_chunks():
    """A refresh full step mid-chunk replays the full graph, whose velocity
    output the sparse graph reads in place as its cache: the later sparse
    steps must then merge with the refresh step's velocity, under its new
    selection, as eager does."""
    # Step 8 of 10: at these seeds its selection differs from step 0's (at step
    # 2 it did not, so a sparse graph left on the first selection passed).
    first_only, conditions, noise = _cuda_policy_and_inputs()
    first = first_only.sample(conditions, noise=noise).selection
    policy, conditions, noise = _cuda_policy_and_inputs(full_steps=(0, 8))
    want = policy.sample(conditions, noise=noise, trace=True)
    assert not torch.equal(want.selection, first)
    policy.engine.config = policy.engine.config.replace(backend="graphs")
    for _ in range(2):
        got = policy.sample(conditions, noise=noise, trace=True)
        assert got.chunk.full_steps == want.chunk.full_steps == (0, 8)
        assert torch.equal(got.selection, want.selection)
        for g, w in zip(got.chunk.records, want.chunk.records):
            assert rel_err(g.v_future, w.v_future) < 1e-4, g.step
            if g.cached is not None:
                assert rel_err(g.cached, w.cached) < 1e-4, g.step
        assert rel_err(got.actions, want.actions) < 1e-4
    assert policy.engine.runners["full"].recorded == 1 and policy.engine.runners["sparse"].recorded == 1
    assert all(run.captured for r in policy.engine.runners.values() for run in r._executors.values())


def test_graph_runners_fill_shared_buffers_once_per_chunk():
    """The static-buffer logic of the graph backend, run on the CPU (no capture):
    per-step inputs are copied at every call, per-chunk ones once per chunk,
    and the full and the sparse step read the chunk's context from one buffer."""
    from sparse_wam_rt.pilot.engine import ProfiledStep, StepRunner
    from sparse_wam_rt.pilot.graphs import StaticBuffers

    policy = make_policy("tiny", backend="eager")
    engine = policy.engine
    conditions, noise = inputs_and_noise(policy, batch=1)
    chunk = policy.sample(conditions, noise=noise)
    bank = StaticBuffers()
    runners = {kind: StepRunner("graphs", buffers=bank) for kind in ("full", "sparse")}  # CPU: no capture
    with torch.inference_mode():
        ctx = engine.adapter.prepare(conditions, unconditional=engine.sampler.branches == 2)
        x_f, x_a = noise
        sigmas, alpha = engine.sigmas("cpu"), engine.alpha("cpu")
        full = ProfiledStep(engine.adapter, ctx, engine.dense_attention, engine.sampler, engine.spec.num_layers, 1)
        want_full = full.fn(*full.inputs(x_f, x_a, sigmas[0], alpha))
        got_full = runners["full"](full, full.inputs(x_f, x_a, sigmas[0], alpha))
        assert all(torch.equal(g, w) for g, w in zip(got_full, want_full))
        assert bank.copies == full.per_step_inputs
        step = engine.build_sparse_step(ctx, chunk.selection)
        cached = torch.randn_like(x_f)
        # fn merges into the cache it is given, in place: its own copy, so that
        # the runner's merge is checked against an untouched cache.
        for k in (1, 2, 3):  # each call against the step function on the same inputs (sigma changes)
            want = step.fn(*step.inputs(x_f, x_a, sigmas[k], cached.clone()))
            got = runners["sparse"](step, step.inputs(x_f, x_a, sigmas[k], cached))
            assert all(torch.equal(g, w) for g, w in zip(got, want)), k
        assert bank.copies == full.per_step_inputs + 3 * step.per_step_inputs
        # The observation embedding (an extra both contexts share) has one buffer.
        (full_exec,), (sparse_exec,) = (r._executors.values() for r in runners.values())
        obs = ctx.extras["observation"]
        slot = lambda s, tensors: next(i for i, t in enumerate(tensors) if t is obs)
        assert (full_exec.static_inputs()[slot(full, full.inputs(x_f, x_a, sigmas[0], alpha))]
                is sparse_exec.static_inputs()[slot(step, step.inputs(x_f, x_a, sigmas[1], cached))])
        # Another selection on the same context (a refresh step's): the
        # per-step inputs, the selection among them, are copied; the context,
        # which did not change, is not.
        before = bank.copies
        step2 = engine.build_sparse_step(ctx, chunk.selection.flip(-1).clone())
        got = runners["sparse"](step2, step2.inputs(x_f, x_a, sigmas[1], cached.clone()))
        want = step2.fn(*step2.inputs(x_f, x_a, sigmas[1], cached.clone()))
        assert all(torch.equal(g, w) for g, w in zip(got, want))
        assert bank.copies - before == step.per_step_inputs


# -- what the recorded steps depend on -------------------------------------------------------

def test_weight_addresses_see_replaced_moved_and_cast_weights_only():
    from sparse_wam_rt.pilot.graphs import WeightAddresses

    model = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.LayerNorm(4))
    watch = WeightAddresses(model)
    assert not watch.moved()  # the first call records
    with torch.no_grad():
        model[0].weight.copy_(torch.randn(4, 3))  # in place: the recorded graphs read the new values
    model.load_state_dict({k: v.clone() for k, v in model.state_dict().items()})
    torch.nn.Linear(2, 2)  # another module's registrations do not concern this one
    assert not watch.moved()
    model[0].weight = torch.nn.Parameter(torch.randn(4, 3))
    assert watch.moved() and not watch.moved()
    model.double()  # new storage under the same Parameter objects
    assert watch.moved()
    model[1] = torch.nn.Identity()  # a submodule swapped
    assert watch.moved() and not watch.moved()
    model[0]._parameters["weight"] = torch.nn.Parameter(torch.randn(4, 3))  # past the hooks (as accelerate does)
    assert watch.moved() and not watch.moved()


def test_replaced_weights_are_recorded_again_on_the_graphs_path(monkeypatch):
    # A CUDA graph would replay the old weights' addresses: the engine notices
    # and records its steps again, with a warning, and the chunk is the new
    # weights' (against an eager policy over a copy of the changed model).
    take_the_graphs_path_on_the_cpu(monkeypatch)
    policy = make_policy("tiny", seed=3)
    inputs, noise = inputs_and_noise(policy, batch=1)
    policy.sample(inputs, noise=noise)
    runners = dict(policy.engine.runners)
    assert runners
    policy.sample(inputs, noise=noise)  # nothing changed: the same runners, no warning
    assert policy.engine.runners == runners
    layer = next(m for m in policy.model.modules() if isinstance(m, torch.nn.Linear))
    layer.weight = torch.nn.Parameter(layer.weight.detach() * 1.5)
    with pytest.warns(RuntimeWarning, match="parameters or buffers were replaced, moved or cast since this policy "
                                            "recorded its CUDA graphs; recording them again"):
        got = policy.sample(inputs, noise=noise)
    assert all(policy.engine.runners[k] is not r for k, r in runners.items() if k in policy.engine.runners)
    monkeypatch.undo()
    import copy
    fresh = make_policy("tiny", seed=3)
    fresh.engine.adapter.model.load_state_dict(copy.deepcopy(policy.model.state_dict()))
    want = fresh.sample(inputs, noise=noise)
    assert torch.equal(got.selection, want.selection) and rel_err(got.actions, want.actions) < 1e-6


def test_settings_that_shape_the_engine_cannot_change_after_enable():
    policy = make_policy("tiny")
    engine = policy.engine
    for change in (dict(cv_penalty=5.0), dict(informative_layers=1), dict(full_steps=(0, 1)),
                   dict(scoring_group_bytes=1 << 20)):
        name, value = next(iter(change.items()))
        with pytest.raises(ValueError, match=rf"SparseConfig.{name} cannot change after enable\(\) .* call enable\(\) "
                                             r"again with the new config \(only backend, keep_scores may change\)"):
            policy.config = policy.config.replace(**change)
    assert engine.config.cv_penalty == 1.0
    inputs, noise = inputs_and_noise(policy, batch=1)
    assert policy.sample(inputs, noise=noise).chunk.scores is not None  # eager keeps them by default
    policy.config = policy.config.replace(backend="eager", keep_scores=False)  # how steps run, what a chunk keeps
    assert engine.config.backend == "eager" and policy.config is engine.config
    assert policy.sample(inputs, noise=noise).chunk.scores is None
    with pytest.raises(AttributeError, match="the sampler cannot change after enable"):
        engine.sampler = engine.sampler
    with pytest.raises(AttributeError, match="property 'sampler' of 'SparseWAMPolicy' object has no setter"):
        policy.sampler = engine.sampler
    with pytest.raises(TypeError, match="config must be a SparseConfig, got dict"):
        engine.config = {}


def test_a_chunk_after_the_model_moved_drops_the_old_devices_recordings():
    policy = make_policy("tiny")
    inputs, noise = inputs_and_noise(policy, batch=1)
    policy.sample(inputs, noise=noise)
    old = dict(policy.engine.runners)
    policy.sample(inputs, noise=noise)
    assert policy.engine.runners == old  # the same device: kept
    policy.engine._recorded_on = torch.device("meta")  # as if they had been made while the model was elsewhere
    policy.sample(inputs, noise=noise)
    assert old and all(policy.engine.runners[k] is not r for k, r in old.items())


def test_run_chunk_after_sample_on_the_graphs_path(monkeypatch):
    # sample() runs in inference mode, so the runners' static buffers are
    # inference tensors: a direct run_chunk must be able to refill them.
    policy = make_policy("tiny")
    inputs, noise = inputs_and_noise(policy, batch=1)
    _, other = inputs_and_noise(policy, batch=1, seed=1)
    want = policy.sample(inputs, noise=noise)  # eager: before the graphs path is taken
    take_the_graphs_path_on_the_cpu(monkeypatch)
    policy.sample(inputs, noise=other)  # the buffers filled in inference mode, with other values
    got = policy.engine.run_chunk(inputs, noise)
    assert torch.equal(got.actions, want.actions) and torch.equal(got.selection, want.selection)


@pytest.mark.parametrize("name, cached", [("fastwam-joint", ("obs",)), ("cosmos3-edge", ("text",))])
def test_the_graphs_path_runs_cached_clean_keys_and_values_as_eager_does(monkeypatch, name, cached):
    """The graphs backend's static buffers and recorded context, on the CPU
    (no capture), with a model that caches its clean keys and values (the
    scaled FastWAM: the observation; the scaled Cosmos Edge, full attention:
    its text prefix): chunks of new conditions, one after another, equal
    eager ones, so the cache is refreshed per chunk and read in place."""
    from sparse_wam_rt.models import scaled_down

    cfg = scaled_down(name).replace(cache_clean_kv=True)
    assert cfg.cached_segments == cached

    def policy():
        return enable(build_model(cfg, seed=5), SparseConfig(core=3, anchors=2, informative_layers=2, backend="eager"),
                      sampler=SamplerConfig(num_steps=3, shift=cfg.shift, guidance_scale=cfg.guidance_scale))
    eager = policy()
    chunks = [inputs_and_noise(eager, batch=1, seed=s) for s in (0, 1, 0)]
    wants = [eager.sample(c, noise=n) for c, n in chunks]
    graphs = policy()
    take_the_graphs_path_on_the_cpu(monkeypatch)
    for (c, n), want in zip(chunks, wants):
        got = graphs.sample(c, noise=n)
        assert torch.equal(got.selection, want.selection)
        assert torch.equal(got.actions, want.actions) and torch.equal(got.future_latents, want.future_latents)
    assert graphs.engine.runners["context"].recorded == 1
    assert not torch.equal(wants[0].actions, wants[1].actions)  # the chunks' conditions differ
