"""The ECU configuration file: defaults, keys, errors that name them, the side-file record."""

import dataclasses
import json
import re
import tomllib
from pathlib import Path

import pytest

from tval_ecu.can.dbc import DEFAULT_DBC_PATH
from tval_ecu.config import (
    MAX_PARTICLES,
    SETTINGS,
    EcuConfig,
    EcuConfigError,
    config_from_dict,
    config_to_dict,
    dbc_to_load,
    default_config,
    load_config,
    render_docs,
    with_particles,
    with_policy,
)
from tval_ecu.core.controller.tuning import TvalTuning
from tval_ecu.core.controller.tval import TvalPolicy
from tval_ecu.core.step import EcuParams
from tval_ecu.tuning_file import default_tuning_path

DOCS = Path(__file__).resolve().parents[2] / "docs" / "configuration.md"


def write(tmp_path, text, name="ecu.toml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_defaults_and_a_full_file(tmp_path):
    base = default_config()
    assert base.step.policy is TvalPolicy.REGULATED and base.step.tuning == TvalTuning()
    tuning = default_tuning_path().read_text().replace("k_s2 = 5.0", "k_s2 = 2.5")
    write(tmp_path, tuning, "my_tuning.toml")
    path = write(
        tmp_path,
        'tuning = "my_tuning.toml"\n[tval]\npolicy = "passive"\n[cycle]\nperiod_ms = 20\n'
        "[estimator]\nparticles = 500\nseed = 3\n",
    )
    config = load_config(path)
    assert config.step.tuning.k_s2 == 2.5 and config.step.policy is TvalPolicy.PASSIVE
    assert config.period_ns == 20_000_000
    assert config.step.estimator.n_particles == 500 and config.step.estimator_seed == 3
    assert base.spin_ns == 500_000 and config.spin_ns == 500_000
    assert load_config(write(tmp_path, "[cycle]\nspin_us = 0\n")).spin_ns == 0


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ('[tval]\npolicy = "sometimes"\n', r"\[tval\].policy = 'sometimes' must be one of"),
        ("[tval]\nmode = 1\n", r"unknown key \[tval\].mode"),
        ('tuning = "missing.toml"\n', "tuning: tuning file .*missing.toml' not found"),
        ("[cycle]\nperiod_ms = 0\n", r"\[cycle\].period_ms = 0 must be >= 1"),
        ("[estimator]\nparticles = 5\n", r"\[estimator\].particles = 5 must be in 10\.\.1000000"),
        (
            "[estimator]\nparticles = 2000000000\n",
            r"\[estimator\].particles = 2000000000 must be in 10\.\.1000000 \(at most 100 times",
        ),
        ("extra = 1\n", "unknown entry 'extra'"),
        ("[cycle]\nspin_us = 10000\n", r"\[cycle\].spin_us = 10000 must be below the period"),
        ("[cycle]\nspin_us = -1\n", r"\[cycle\].spin_us = -1 must be >= 0"),
        ("[cycle]\nmax_rx_frames = 0\n", r"\[cycle\].max_rx_frames = 0 must be >= 1"),
        ("[cycle]\nperiod_ms = 1.5\n", r"\[cycle\].period_ms = 1.5 must be an integer"),
        ("cycle = 1\n", r"ecu.toml: cycle must be a table"),
        ("vehicle = 1\n", r"ecu.toml: vehicle must be a path string"),
        ("[tval]\nmode = 1\n", r"allowed: \('policy',\)$"),
        ("[fallback]\nramp_nm_s = 0\n", r"\[fallback\].ramp_nm_s = 0 must be finite and > 0"),
        ("[estimator]\ngate_sigma = true\n", r"\[estimator\].gate_sigma = True must be a number"),
        ("[estimator]\nparticles = -1\n", r"\[estimator\].particles = -1 must be >= 0"),
        ("[monitor]\nresync_frames = 1\n", r"ecu.toml: monitor resync_frames = 1 must be >= 2"),
    ],
)
def test_bad_values_name_their_key(tmp_path, text, message):
    path = write(tmp_path, text)
    with pytest.raises(EcuConfigError, match=message) as caught:
        load_config(path)
    assert str(caught.value).count(str(path)) == 1  # the file, named once


def test_every_setting_goes_to_a_field_whose_default_it_documents(tmp_path):
    """A file that sets every value to its documented default is the default configuration."""
    holders = {"step": EcuParams, "config": EcuConfig}
    for s in SETTINGS:
        if s.kind in ("int", "number", "positive") and s.holder in holders:
            fields = {f.name: f.default for f in dataclasses.fields(holders[s.holder])}
            assert isinstance(s.default, int | float)
            assert s.default * s.scale == fields[s.field_name], s.name
    example = re.search(r"```toml\n(.*?)```", render_docs(), re.DOTALL)
    assert example is not None
    path = write(tmp_path, example.group(1))
    assert len(tomllib.loads(example.group(1))) == len({s.section for s in SETTINGS} - {""})
    assert config_to_dict(load_config(path)) == config_to_dict(default_config())
    assert load_config(path).spin_ns == default_config().spin_ns


def test_docs_are_the_rendered_schema():
    """docs/configuration.md is generated; after changing SETTINGS regenerate it with
    ``.venv/bin/python -m tval_ecu.config > docs/configuration.md``."""
    assert DOCS.read_text() == render_docs(), (
        "docs/configuration.md is out of date: run "
        "`.venv/bin/python -m tval_ecu.config > docs/configuration.md`"
    )


def test_the_dbc_is_the_options_then_the_files_then_the_environments(tmp_path, monkeypatch):
    monkeypatch.delenv("TVAL_DBC", raising=False)
    config = load_config(write(tmp_path, 'dbc = "my.dbc"\n'))
    assert config.dbc_path == tmp_path / "my.dbc"
    assert dbc_to_load(tmp_path / "flag.dbc", config) == tmp_path / "flag.dbc"
    assert dbc_to_load(None, config) == tmp_path / "my.dbc"
    assert dbc_to_load(None, default_config()) == DEFAULT_DBC_PATH
    monkeypatch.setenv("TVAL_DBC", str(tmp_path / "env.dbc"))
    assert dbc_to_load(None, default_config()) == tmp_path / "env.dbc"
    assert dbc_to_load(None, config) == tmp_path / "my.dbc"


def test_a_bad_tuning_value_names_the_tuning_key(tmp_path):
    write(tmp_path, "[energy]\nk_s1 = 1.0\n", "t.toml")
    with pytest.raises(EcuConfigError, match=r"tuning: .*t.toml: table \[blend\] is missing"):
        load_config(write(tmp_path, 'tuning = "t.toml"\n'))


def test_side_file_record_round_trips_tuning_and_policy():
    config = with_policy(default_config(), TvalPolicy.ALWAYS_ON)
    back = config_from_dict(config_to_dict(config), "record")
    assert back.step == config.step and back.spin_ns == config.spin_ns
    # Every field that decides the outputs is in the record (derived ones are rebuilt,
    # the published figures' ranges come from the DBC the ECU runs with).
    recorded = set(config_to_dict(config))
    assert {f.name for f in dataclasses.fields(EcuParams) if f.init} - {"ranges"} <= recorded
    assert {f.name for f in dataclasses.fields(EcuConfig)} - recorded == {
        "step",
        "dbc_path",
        "source",
    }
    # A record from before the spin existed did not spin.
    record = config_to_dict(config)
    del record["spin_ns"]
    assert config_from_dict(record, "record").spin_ns == 0
    record["period_ns"] = "ten"
    with pytest.raises(EcuConfigError, match=r"record: not an ECU configuration record: Value"):
        config_from_dict(record, "record")
    record = config_to_dict(config)
    del record["tuning"]
    with pytest.raises(EcuConfigError, match="not an ECU configuration record"):
        config_from_dict(record, "record")
    # A record from before the minimum speed existed replays without it.
    record = config_to_dict(config)
    del record["tuning"]["min_speed_m_s"]
    assert config_from_dict(record, "record").step.tuning.min_speed_m_s == 0.0
    assert config.step.tuning.min_speed_m_s == 5.0
    # Nor the wait for D to settle: it releases at release_s, as that ECU did.
    record = config_to_dict(config)
    for key in ("settle_window_s", "settle_tol", "max_dwell_s"):
        del record["tuning"][key]
    assert config_from_dict(record, "record").step.tuning.max_dwell_s == 0.0
    assert config.step.tuning.max_dwell_s == 2.0
    # Nor the front's share of a rear force change: it answered all of it.
    record = config_to_dict(config)
    del record["tuning"]["front_anticipation"]
    assert config_from_dict(record, "record").step.tuning.front_anticipation == 1.0
    assert config.step.tuning.front_anticipation == 0.75


def test_a_record_with_infinite_torque_limits_is_refused():
    """A side file may hold ``Infinity`` (json reads it as a float): refused by name."""
    data = json.loads(json.dumps(config_to_dict(default_config())))
    data["vehicle"]["max_drive_torque_nm"] = float("inf")
    with pytest.raises(
        EcuConfigError, match=r"json: vehicle\.max_drive_torque_nm = inf must be a finite"
    ):
        config_from_dict(data, "run.log.ecu.json")


def test_too_many_particles_are_refused_before_any_array_exists():
    """2e9 particles would ask numpy for 104 GiB: refused with the limit, wherever given."""
    assert with_particles(default_config(), MAX_PARTICLES).step.estimator.n_particles == 10**6
    with pytest.raises(EcuConfigError, match=r"^--particles 2000000000 must be in 10\.\.1000000"):
        with_particles(default_config(), 2_000_000_000)
    data = config_to_dict(default_config())
    data["estimator"]["n_particles"] = 2_000_000_000
    with pytest.raises(EcuConfigError, match=r"^run.log.ecu.json: estimator.n_particles = 2000"):
        config_from_dict(data, "run.log.ecu.json")
    data["estimator"]["n_particles"] = 2e9  # a JSON number with an exponent is a float
    with pytest.raises(EcuConfigError, match=r"n_particles = 2000000000.0 must be an integer"):
        config_from_dict(data, "run.log.ecu.json")


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"[cycle]\nperiod_ms = 10\n# \xff\n", r"ECU configuration '.*ecu.toml' is not UTF-8 text"),
        (bytes(range(256)), r"ECU configuration '.*ecu.toml' is not UTF-8 text"),
        (
            b"a = " + b"[" * 5000 + b"]" * 5000,
            r"ECU configuration '.*ecu.toml' is not valid TOML: nested too deeply",
        ),
        (None, r"ECU configuration '.*ecu.toml' is a folder, not a file"),
    ],
)
def test_unreadable_files_are_one_line_errors(tmp_path, content, message):
    path = tmp_path / "ecu.toml"
    if content is None:
        path.mkdir()
    else:
        path.write_bytes(content)
    with pytest.raises(EcuConfigError, match=message):
        load_config(path)
