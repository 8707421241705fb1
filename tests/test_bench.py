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
    assert "select_tokens" in capsys.readouterr().out


def test_unknown_section_is_rejected(kernels, capsys):
    with pytest.raises(SystemExit) as exc:
        kernels.main(["--device", "cpu", "--sections", "selection,bogus"])
    assert exc.value.code == 2
    assert "--sections" in capsys.readouterr().err
