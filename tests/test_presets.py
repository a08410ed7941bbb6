"""Presets parse into their kind's frozen config: every key and type checked in one line."""

from __future__ import annotations

import pytest

from stair_bench.cli import main
from stair_bench.data.resample import ResampleConfig
from stair_bench.errors import ConfigError
from stair_bench.policy.registry import load_preset, parse_preset, presets_dir


def _write(tmp_path, text: str):
    path = tmp_path / "p.toml"
    path.write_text(text)
    return str(path)


def test_every_shipped_preset_loads_and_round_trips():
    for path in sorted(presets_dir().glob("*.toml")):
        preset = load_preset(path.stem)
        again = parse_preset(preset.to_dict(), preset.name, "config.json")
        assert again == preset, path.name


def test_defaults_live_in_the_configs_and_agree_with_the_shipped_presets():
    rs = load_preset("resample").resample
    assert (rs.radius, rs.lambda_, rs.mode) == (ResampleConfig.radius, ResampleConfig.lambda_, "loss")
    stair = load_preset("stair").options
    assert stair == type(stair)()  # stair.toml states the defaults
    assert load_preset("baseline").resample == ResampleConfig()  # not enabled


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('model = "chunk"\n[resample]\nenabled = true\nlamda = 4.0\n',
         "unknown key 'lamda' in [resample]; valid keys: enabled, lambda, mode, radius, weights"),
        ('model = "chunk"\n[resample]\nradius = "ten"\n', "[resample] radius must be an integer, got 'ten'"),
        ('model = "chunk"\n[resample]\nmode = "weights"\n', "[resample] mode must be one of 'loss', 'sampling'"),
        ('model = "chunk"\n[resample]\nenabled = 1\n', "[resample] enabled must be true or false, got 1"),
        ('model = "chunk"\n[resample]\nlambda = "four"\n', "[resample] lambda must be a number, got 'four'"),
        ('model = "stair"\n[stair]\nlambda_dyn = [1]\n', "[stair] lambda_dyn must be a number, got [1]"),
        ('model = "chunk"\n[resample]\nlambda = -2.0\n', "[resample] lambda must be > 0"),
        ('model = "stair"\n[stair]\nclip_offsets = [0, 1.5]\n', "[stair] clip_offsets must be a list of int"),
        ('model = "stair"\n[stair]\nstage1_fraction = 2.0\n', "stage1_fraction must be in [0, 1]"),
        ('model = "chunk"\n[stair]\nlambda_dyn = 0.3\n', "unknown key 'stair'; valid keys: model, resample"),
        ('model = "chunky"\n', "model must be one of ['bc', 'chunk', 'stair'] or 'package.module:Class'"),
        ('[resample]\nenabled = true\n', "no `model`"),
        ('model = "chunk"\nresample = 3\n', "[resample] must be a table of keys, got 3"),
        ('model = "chunk"\n[resample\n', "not valid TOML"),
        ('model = "tests.fixtures.curation:alignment_only"\n', "is not a subclass of stair_bench.policy.base.Policy"),
    ],
)  # fmt: skip
def test_a_bad_preset_fails_in_one_line_naming_file_and_key(tmp_path, text, message):
    path = _write(tmp_path, text)
    with pytest.raises(ConfigError) as err:
        load_preset(path)
    assert message in str(err.value) and str(err.value).startswith(path) and "\n" not in str(err.value)


def test_the_cli_reports_a_misspelt_key_in_one_line(tmp_path, capsys):
    path = _write(tmp_path, 'model = "chunk"\n[resample]\nenabled = true\nlamda = 4.0\n')
    assert main(["train", "--policy", path, "--out", str(tmp_path), "--data-dir", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "unknown key 'lamda' in [resample]" in err and path in err


def test_a_user_policy_has_its_own_options_table(tmp_path):
    path = _write(tmp_path, 'model = "tests.fixtures.mean_policy:MeanPolicy"\n[mean]\nscale = 0.5\n')
    preset = load_preset(path)
    assert preset.options.scale == 0.5 and preset.to_dict()["mean"] == {"scale": 0.5}
    with pytest.raises(ConfigError, match=r"unknown key 'scal' in \[mean\]; valid keys: scale"):
        load_preset(_write(tmp_path, 'model = "tests.fixtures.mean_policy:MeanPolicy"\n[mean]\nscal = 0.5\n'))
