"""The fixed-shape execution backends: buffer refresh and shape checks run on
the CPU; capture and replay run where a GPU is present."""

import pytest
import torch

import collections
import dataclasses

from sparse_wam_rt.pilot.graphs import StaticBuffers, StaticStep, TensorTree, resolve_backend


def affine(x, index):
    return x * 2 + index.to(x.dtype).unsqueeze(-1), x.sum()


def test_resolve_backend():
    assert resolve_backend("auto", "cpu") == "eager"
    assert resolve_backend("auto", "cuda") == "compile+graphs"
    assert resolve_backend("compile", "cpu") == "compile"
    with pytest.raises(ValueError, match="needs a CUDA device, got cpu"):
        resolve_backend("graphs", "cpu")
    with pytest.raises(ValueError, match="backend must be one of"):
        resolve_backend("fast", "cpu")


def test_static_step_refreshes_buffers_and_checks_shapes():
    g = torch.Generator().manual_seed(3)
    x0, i0 = torch.randn(2, 5, 3, generator=g), torch.randint(0, 9, (2, 5), generator=g)
    step = StaticStep(affine, [x0, i0], capture=False)
    x1, i1 = torch.randn(2, 5, 3, generator=g), torch.randint(0, 9, (2, 5), generator=g)
    out, total = step(x1, i1)
    torch.testing.assert_close(out, affine(x1, i1)[0])
    torch.testing.assert_close(total, x1.sum())
    # The static buffers now hold the new inputs, not copies of the example.
    assert torch.equal(step.static_inputs()[0], x1) and not torch.equal(step.static_inputs()[0], x0)
    assert step.replays == 1 and not step.captured
    with pytest.raises(ValueError, match=r"input 0 must be \(2, 5, 3\) torch.float32 on cpu as at capture, got \(2, 6, 3\)"):
        step(torch.randn(2, 6, 3), i1)
    with pytest.raises(ValueError, match="input 1 must be .*torch.int64.*got .*torch.int32"):
        step(x1, i1.int())
    with pytest.raises(ValueError, match="takes 2 inputs, got 1"):
        step(x1)
    with pytest.raises(TypeError, match=r"inputs\[1\] must be a tensor"):
        step(x1, 3)


def test_static_buffers_copy_only_what_they_do_not_hold():
    bank = StaticBuffers()
    a, b = torch.randn(4, 3), torch.randn(4, 3)
    buf = bank.adopt(a)
    assert bank.adopt(a) is buf and bank.adopt(b) is not buf  # one buffer per seeding tensor
    bank.fill(buf, a)
    assert bank.copies == 0 and torch.equal(buf, a)  # holds a already
    bank.fill(buf, b)
    assert bank.copies == 1 and torch.equal(buf, b)
    bank.fill(buf, b)
    assert bank.copies == 1
    bank.fill(buf, b, always=True)
    assert bank.copies == 2
    b.add_(1.0)
    bank.new_epoch()  # what a buffer holds is forgotten: b is copied again
    bank.fill(buf, b)
    assert bank.copies == 3 and torch.equal(buf, b)
    bank.fill(buf, buf)  # its own buffer: nothing to copy
    assert bank.copies == 3


def test_static_step_copies_every_input_by_default():
    x, i = torch.randn(2, 5, 3), torch.randint(0, 9, (2, 5))
    step = StaticStep(affine, [x, i], capture=False)
    x.mul_(3.0)  # modified in place: a standalone step must not trust identity
    torch.testing.assert_close(step(x, i)[0], affine(x, i)[0])
    assert step.buffers.copies == 2


def test_one_tensor_in_two_slots_gets_two_buffers():
    x = torch.randn(2, 5, 3)
    step = StaticStep(lambda a, b: a - b, [x, x], capture=False)  # same object in both slots
    a, b = torch.randn(2, 5, 3), torch.randn(2, 5, 3)
    torch.testing.assert_close(step(a, b), a - b)
    s0, s1 = step.static_inputs()
    assert s0 is not s1


def test_steps_of_one_bank_share_per_call_buffers():
    # Inputs copied at every call share one buffer per position and shape
    # across the bank's steps (they replay one after the other).
    g = torch.Generator().manual_seed(11)
    bank = StaticBuffers()
    i0 = torch.randint(0, 9, (2, 5), generator=g)
    first = StaticStep(affine, [torch.randn(2, 5, 3, generator=g), i0], capture=False, buffers=bank,
                       per_call_inputs=1)
    second = StaticStep(lambda a, b: a * b, [torch.randn(2, 5, 3, generator=g), torch.randn(2, 5, 3, generator=g)],
                        capture=False, buffers=bank, per_call_inputs=1)
    other_shape = StaticStep(lambda a: a + 1, [torch.randn(2, 6, 3, generator=g)], capture=False, buffers=bank)
    assert first.static_inputs()[0] is second.static_inputs()[0]
    assert other_shape.static_inputs()[0] is not first.static_inputs()[0]
    for _ in range(2):  # interleaved calls each see their own inputs
        x1, x2, w = (torch.randn(2, 5, 3, generator=g) for _ in range(3))
        got1, got2 = first(x1, i0)[0], second(x2, w)
        torch.testing.assert_close(got1, affine(x1, i0)[0])
        torch.testing.assert_close(got2, x2 * w)


def test_a_registered_output_is_read_in_place():
    # A recorded step's output (rewritten in place by each replay) that a
    # later step takes as input is that step's buffer: never cloned or copied.
    g = torch.Generator().manual_seed(12)
    bank = StaticBuffers()
    output = torch.randn(2, 5, 3, generator=g)
    bank.share_outputs([output])
    step = StaticStep(lambda a, c: a + c, [torch.randn(2, 5, 3, generator=g), output], capture=False,
                      buffers=bank, per_call_inputs=2)
    assert step.static_inputs()[1] is output
    x = torch.randn(2, 5, 3, generator=g)
    torch.testing.assert_close(step(x, output), x + output)
    output.mul_(-2.0)  # what the next replay of its own step does
    torch.testing.assert_close(step(x, output), x + output)
    assert bank.copies == 2  # x at each call, the output never
    with pytest.raises(ValueError, match="reads a recorded step's output in place"):
        step(x, torch.randn(2, 5, 3, generator=g))


@dataclasses.dataclass
class _Conditions:
    obs: torch.Tensor
    text: torch.Tensor | None = None
    names: tuple = ("a", "b")


_Pair = collections.namedtuple("_Pair", "k v")


def test_tensor_tree_round_trip_and_structure():
    a, b, c, d = (torch.randn(n, 3) for n in (2, 3, 4, 5))
    value = {"cond": _Conditions(a, None), "kv": [_Pair(b, c), (d, 1.5, "x")], "dtype": torch.bfloat16,
             "shape": torch.Size([2, 3])}
    tree = TensorTree(value)
    assert tree.count == 4 and all(t is w for t, w in zip(tree.tensors, (a, b, c, d)))
    fresh = [torch.randn_like(t) for t in tree.tensors]
    back = tree.shell().rebuild(fresh)  # a shell keeps no tensor and still rebuilds
    assert tree.shell().tensors == []
    assert isinstance(back["cond"], _Conditions) and back["cond"].text is None and back["cond"].names == ("a", "b")
    assert back["cond"].obs is fresh[0]
    assert isinstance(back["kv"][0], _Pair) and back["kv"][0].v is fresh[2]
    assert type(back["kv"][1]) is tuple and back["kv"][1][0] is fresh[3] and back["kv"][1][1:] == (1.5, "x")
    assert back["dtype"] is torch.bfloat16 and type(back["shape"]) is torch.Size and back["shape"] == (2, 3)
    assert type(back["kv"]) is list
    # Equal structures differ only in tensors; a None where a tensor was, or a
    # different constant, is another structure.
    assert TensorTree(back).structure == tree.structure and tree.difference(TensorTree(back)) is None
    assert TensorTree({**value, "cond": _Conditions(a, b)}).structure != tree.structure
    assert TensorTree({**value, "dtype": torch.float16}).structure != tree.structure
    # difference() names the first leaf that differs, with both sides.
    changes = {
        "v['cond'].text: None -> a tensor": {**value, "cond": _Conditions(a, b)},
        "v['dtype']: torch.bfloat16 -> torch.float16": {**value, "dtype": torch.float16},
        "v['kv'][1][1]: 1.5 -> 2.5": {**value, "kv": [_Pair(b, c), (d, 2.5, "x")]},
        "v['kv']: 2 items -> 1": {**value, "kv": [_Pair(b, c)]},
        "v['kv'][0]: a _Pair -> a tuple": {**value, "kv": [(b, c), (d, 1.5, "x")]},
        "v: fields/keys ['cond', 'kv', 'dtype', 'shape'] -> ['cond', 'kv', 'dtype']":
            {k: x for k, x in value.items() if k != "shape"},
    }
    for want, changed in changes.items():
        assert tree.difference(TensorTree(changed), "v") == want
    with pytest.raises(ValueError, match="4 tensors expected, got 3"):
        tree.rebuild(fresh[:3])
    with pytest.raises(TypeError, match=r"conditions\.obs: a object is neither a tensor"):
        TensorTree(_Conditions(object()), what="conditions")
    anything = object()  # a step's context passes other objects through
    assert TensorTree({"x": a, "fn": anything}, opaque_leaves=True).shell().rebuild([b])["fn"] is anything


def test_static_step_capture_needs_cuda_tensors():
    with pytest.raises(ValueError, match="needs every example input on a CUDA device"):
        StaticStep(affine, [torch.randn(2, 3, 1), torch.zeros(2, 3, dtype=torch.long)], capture=True)


def test_capture_device_problem_names_the_device_to_set():
    from sparse_wam_rt.pilot.graphs import capture_device_problem
    assert capture_device_problem(0, 0, None) is None and capture_device_problem(1, 1, 1) is None
    assert "call torch.cuda.set_device(1)" in capture_device_problem(1, 0, None)
    assert "the current device is cuda:0" in capture_device_problem(1, 0, 0)
    problem = capture_device_problem(1, 1, 0)
    assert "first CUDA graph on cuda:0" in problem and "tensors on cuda:1 would be empty" in problem


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a GPU")
def test_cuda_graph_replay_matches_eager():
    g = torch.Generator(device="cuda").manual_seed(5)
    x = torch.randn(4, 33, 7, device="cuda", generator=g)
    idx = torch.randint(0, 50, (4, 33), device="cuda", generator=g)
    step = StaticStep(affine, [x, idx], capture=True)
    for _ in range(3):
        x2 = torch.randn(4, 33, 7, device="cuda", generator=g)
        i2 = torch.randint(0, 50, (4, 33), device="cuda", generator=g)
        out, total = step(x2, i2)
        ref_out, ref_total = affine(x2, i2)
        assert torch.equal(out, ref_out) and torch.allclose(total, ref_total)


def test_a_step_reading_a_recorded_output_in_place_is_keyed_by_that_tensor():
    # A step recorded against one upstream output must not be replayed with
    # another (its graph reads the first in place): the runner keys it apart.
    from sparse_wam_rt.pilot.engine import StepRunner

    class Step:
        def structure(self):
            return ()

    runner, step = StepRunner("eager"), Step()
    first, second = torch.zeros(3), torch.zeros(3)
    assert runner._signature(step, [first]) == runner._signature(step, [second])
    runner.buffers.share_outputs([first])
    runner.buffers.share_outputs([second])
    assert runner._signature(step, [first]) != runner._signature(step, [second])
    assert runner._signature(step, [first]) == runner._signature(step, [first])
    plain = torch.zeros(3)
    assert runner._signature(step, [plain]) == runner._signature(step, [torch.zeros(3)])
