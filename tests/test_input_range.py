"""benchmarks/input_range.py: the normalised inputs of a run, read from its files."""

import json

import pytest
import torch

from reshil import cli, files
from reshil.run_folder import RunFolder
from tests.conftest import tiny  # noqa: F401

from conftest import load_benchmark


@pytest.fixture(scope="module")
def run(tiny, tmp_path_factory):  # noqa: F811
    out = tmp_path_factory.mktemp("input-range") / "run"
    assert cli.main(["train", "res_hil", *tiny, "--out", str(out), "--quiet"]) == 0
    return out


def test_it_reports_the_run_s_own_normalised_inputs(run, capsys):
    input_range = load_benchmark("input_range")
    result = input_range.input_range(run)
    policy = torch.load(run / "policy.pt", weights_only=True)
    loc, scale = (policy["actor"][f"module.normalise.{name}"] for name in ("loc", "scale"))
    checkpoint = RunFolder(run).latest_checkpoint()
    online = checkpoint / "buffers" / "online"
    rows = json.loads((online / "buffer.json").read_text())["rows"]
    observations = files.load_memmap(online / "rows", what="rows").get("observation")[:rows]
    z = ((observations - loc) / scale).abs()
    # 60 transitions collected; the 3-step returns hold the newest back until they are whole
    assert result["online_rows"] == rows and 50 < rows <= 60
    assert result["values"] == loc.numel() == policy["observation_dim"]
    assert result["max_abs_z"] == pytest.approx(float(z.max()))
    assert result["mean_abs_z"] == pytest.approx(float(z.mean()))
    shares = [result[f"rows_above_{threshold:g}"] for threshold in input_range.THRESHOLDS]
    assert shares == [pytest.approx(float((z.max(-1).values > threshold).float().mean()))
                      for threshold in input_range.THRESHOLDS]
    assert 1 >= shares[0] >= shares[1] >= shares[2] >= 0
    assert result["floored"] == int((scale <= 1.0001e-3).sum())
    # each value named by its entry: the state entries' sizes add up to the observation
    names = input_range.value_names(RunFolder(run), result["values"])
    metadata = json.loads((run / "base" / "demos" / "metadata.json").read_text())
    assert list(dict.fromkeys(names)) == metadata["observation_keys"]
    assert names[:12] == ["tcp_pose"] * 6 + ["wrench"] * 6  # position and rotation; F, T
    assert result["max_in"] == names[int(z.max(0).values.argmax())]
    assert input_range.main([str(run), "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == [result]


def test_a_folder_without_a_checkpoint_is_a_one_line_error(run, tmp_path, capsys):
    input_range = load_benchmark("input_range")
    folder = tmp_path / "copy"
    folder.mkdir()
    (folder / "policy.pt").write_bytes((run / "policy.pt").read_bytes())
    with pytest.raises(SystemExit) as exit_info:
        input_range.main([str(folder)])
    error = capsys.readouterr().err
    assert exit_info.value.code == 2 and "holds no checkpoint" in error
    assert len(error.strip().splitlines()) == 1
