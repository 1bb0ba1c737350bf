import itertools
import textwrap

import pytest

from sim_bench.scenario import (
    MAX_DURATION_S,
    MIN_DURATION_S,
    ScenarioError,
    builtin_scenarios,
    check_duration_s,
    check_seed,
    load_scenario,
)

GOOD = """
name = "t"
seed = 1
[cycle]
name = "EUDC"
speed_offset_m_s = 2.0
[[surface]]
t_s = 0.0
name = "dry"
[[surface]]
t_s = 120.0
B = 9.0
C = 1.5
D = 0.55
E = 0.3
rain_sensor = "rain"
"""


def write(tmp_path, text):
    f = tmp_path / "s.toml"
    f.write_text(textwrap.dedent(text))
    return f


def test_builtin_scenarios_load():
    names = builtin_scenarios()
    assert {"eudc-mixed", "eudc-dry", "short-mixed", "short-dry"} <= set(names)
    for name in names:
        load_scenario(name)


def test_eudc_mixed_has_the_papers_features():
    s = load_scenario("eudc-mixed")
    assert s.duration_s == 400.0
    assert len(s.surfaces.changes) - 1 == 9
    sec = 1_000_000_000
    assert s.surfaces.surface_at(65 * sec).name == "snow"
    assert s.surfaces.surface_at(319 * sec).name == "snow"
    assert s.surfaces.surface_at(320 * sec).name == "wet"
    assert s.surfaces.surface_at(337 * sec).name == "wet"
    assert s.cycle.speed_at(340.0) == pytest.approx(35.33, abs=0.01)


def test_eudc_silent_change_has_silent_and_visible_changes_while_moving():
    from sim_bench.learning import CHANGE_MATCH_S, MOVING_SPEED_M_S, SILENT_CHANGE_FRACTION

    s = load_scenario("eudc-silent-change")
    changes = s.surfaces.changes
    kinds = []
    for old, new in itertools.pairwise(changes):
        d_old, d_new = float(old.surface.tyre.D), float(new.surface.tyre.D)
        if old.surface.rain_sensor != new.surface.rain_sensor:
            kinds.append("visible")
        else:
            rel = abs(d_new - d_old) / d_old
            kinds.append("silent" if rel >= SILENT_CHANGE_FRACTION else "minor")
        # Each change while moving, each road longer than a detection's window.
        assert s.cycle.speed_at(new.t_ns / 1e9) > MOVING_SPEED_M_S
        assert (new.t_ns - old.t_ns) / 1e9 > CHANGE_MATCH_S
    assert kinds == ["silent", "silent", "visible", "silent", "visible"]
    gravel, polished = changes[1].surface, changes[4].surface
    assert (gravel.tyre.C, gravel.tyre.D, gravel.rain_sensor) == (1.65, 0.60, "dry")
    assert (changes[3].surface.tyre.D, polished.tyre.D, polished.rain_sensor) == (0.7, 0.45, "rain")


def test_good_file_and_explicit_surface(tmp_path):
    s = load_scenario(write(tmp_path, GOOD))
    assert s.duration_s == 400.0  # the cycle's length
    assert s.surfaces.surface_at(130 * 10**9).tyre.D == 0.55
    assert s.surfaces.rain_sensor_at(130 * 10**9) == "rain"


def test_cycle_start(tmp_path):
    s = load_scenario(
        write(
            tmp_path,
            GOOD.replace("speed_offset_m_s = 2.0", "speed_offset_m_s = 2.0\nstart_s = 25.0"),
        )
    )
    assert s.cycle.speed_at(0.0) == pytest.approx(15 / 3.6 + 2.0)
    assert s.duration_s == pytest.approx(375.0)  # the rest of the cycle
    assert load_scenario("short-mixed").cycle.speed_at(0.0) == pytest.approx(15 / 3.6 + 2.0)


def test_rain_sensor_delay(tmp_path):
    text = GOOD.replace('rain_sensor = "rain"', 'rain_sensor = "rain"\nrain_sensor_delay_s = 0.5')
    s = load_scenario(write(tmp_path, text))
    assert s.surfaces.surface_at(120 * 10**9).tyre.D == 0.55
    assert s.surfaces.rain_sensor_at(120_499_999_999) == "dry"
    assert s.surfaces.rain_sensor_at(120_500_000_000) == "rain"


def test_vehicle_override(tmp_path):
    s = load_scenario(write(tmp_path, GOOD + "\n[vehicle]\nmass_kg = 1800.0\n"))
    assert s.vehicle.mass_kg == 1800.0
    s = load_scenario(write(tmp_path, GOOD + "\n[vehicle]\nmass_kg = 1800\n"))
    assert s.vehicle.mass_kg == 1800.0 and isinstance(s.vehicle.mass_kg, float)


@pytest.mark.parametrize(
    ("table", "message"),
    [
        ('mass_kg = "x"', r"s.toml: vehicle.mass_kg = 'x' must be a number"),
        ("mass_kg = inf", r"s.toml: vehicle.mass_kg = inf must be finite"),
        ("mass_kg = true", r"s.toml: vehicle.mass_kg = True must be a number"),
        # The first bad entry in the table's order is the one named.
        ('mass = "x"\nmass_kg = "y"', r"s.toml: vehicle: unknown key 'mass'; allowed keys: "),
        ('mass_kg = "y"\nmass = "x"', r"s.toml: vehicle.mass_kg = 'y' must be a number"),
        ('label = "x"', r"unknown key 'label'; allowed keys: air_density_kg_m3, "),
    ],
)
def test_bad_vehicle_overrides_name_the_key(tmp_path, table, message):
    with pytest.raises(ScenarioError, match=message):
        load_scenario(write(tmp_path, GOOD + "\n[vehicle]\n" + table + "\n"))


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (
            ('name = "t"', 'name = "t"\ncolour = "red"'),
            r"unknown key 'colour'; allowed keys: name, duration_s",
        ),
        (('name = "t"\n', ""), "name is missing"),
        (
            ('[cycle]\nname = "EUDC"', '[cycle]\nname = "FTP"'),
            "unknown cycle 'FTP'; built-in cycles: EUDC, NEDC, WLTC3b",
        ),
        (
            ("t_s = 120.0", "t_s = 0.0"),
            r"surface\[1\].t_s = 0.0 must be greater than surface\[0\].t_s",
        ),
        (
            ("D = 0.55", "D = 1.7"),
            r"surface\[1\].D = 1.7 .* outside the estimator prior D in \[0.05, 1.6\]",
        ),
        (("C = 1.5", "C = 2.0"), r"surface\[1\].C = 2.0 .* prior C in \[1.3, 1.7\]"),
        (("E = 0.3\n", ""), r"surface\[1\] needs name .* missing: E"),
        (
            ('rain_sensor = "rain"', 'rain_sensor = "fog"'),
            r"rain_sensor = 'fog'; allowed: dry, rain, snow",
        ),
        (
            ('name = "dry"', 'name = "gravel"'),
            r"'gravel' is not a built-in surface; allowed: dry, wet, snow, ice",
        ),
        (
            ("D = 0.55", "D = 0.03"),
            r"surface\[1\].D = 0.03 .* outside .* allow_outside_prior",
        ),
        (("seed = 1", "seed = -3"), r"seed = -3 must be an integer in 0\.\.9223372036854775807"),
        (
            ("seed = 1", f"seed = {2**63}"),
            r"seed = 9223372036854775808 must be an integer in 0\.\.",
        ),
        (
            ("seed = 1", "seed = 1\nduration_s = 0.05"),
            r"s.toml: duration_s = 0.05 must be a finite number of seconds in 0.1..3600",
        ),
        (("seed = 1", "seed = 1\nduration_s = inf"), r"duration_s = inf must be a finite number"),
        (("seed = 1", "seed = 1\nduration_s = 3600.5"), r"duration_s = 3600.5 must be .* an hour"),
        (
            ('name = "dry"', 'name = "dry"\nrain_sensor_delay_s = 1e300'),
            r"surface\[0\].rain_sensor_delay_s = 1e\+300 must be in 0..3600 s",
        ),
        (
            ("seed = 1", "seed = 1\nduration_s = 100.0"),
            r"surface\[1\].t_s = 120.0 is not before the end",
        ),
        (
            ("speed_offset_m_s = 2.0", 'speed_offset_m_s = "2"'),
            "cycle.speed_offset_m_s = '2' must be a number",
        ),
        (
            ('[cycle]\nname = "EUDC"', '[cycle]\nname = "EUDC"\nfile = "x.csv"'),
            "exactly one of name",
        ),
        (("t_s = 0.0\n", "t_s = 0.0\nrain = 1\n"), r"unknown key surface\[0\].'rain'"),
        (
            ("speed_offset_m_s = 2.0", "speed_offset_m_s = 2.0\nstart_s = 400.0"),
            r"cycle: start_s = 400.0 must lie in \[0, 400.0\)",
        ),
        (("speed_offset_m_s = 2.0", "speed_offset_m_s = 2.0\nstart_s = true"), "start_s"),
    ],
)
def test_bad_scenarios_name_the_field(tmp_path, change, message):
    old, new = change
    assert old in GOOD
    with pytest.raises(ScenarioError, match=message):
        load_scenario(write(tmp_path, GOOD.replace(old, new, 1)))


def test_more_bad_inputs(tmp_path):
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(write(tmp_path, "name = "))
    with pytest.raises(ScenarioError, match="unknown scenario 'nope'"):
        load_scenario("nope")
    with pytest.raises(ScenarioError, match=r"missing table \[cycle\]"):
        load_scenario(write(tmp_path, 'name = "x"\n[[surface]]\nt_s = 0.0\nname = "dry"\n'))
    with pytest.raises(ScenarioError, match=r"no \[\[surface\]\] entries"):
        load_scenario(write(tmp_path, 'name = "x"\n[cycle]\nname = "EUDC"\n'))
    with pytest.raises(ScenarioError, match="unknown key 'mass'"):
        load_scenario(write(tmp_path, GOOD + "\n[vehicle]\nmass = 1.0\n"))
    with pytest.raises(ScenarioError, match=r"mass_kg = -1\.0 must be > 0"):
        load_scenario(write(tmp_path, GOOD + "\n[vehicle]\nmass_kg = -1.0\n"))
    with pytest.raises(ScenarioError, match=r"gnss_rate_hz = 30\.0 Hz gives a period"):
        load_scenario(write(tmp_path, GOOD + "\n[sensors]\ngnss_rate_hz = 30.0\n"))
    bad_csv = tmp_path / "c.csv"
    bad_csv.write_text("t_s,speed_kmh\n0,0\nx,1\n")
    text = GOOD.replace('[cycle]\nname = "EUDC"', '[cycle]\nfile = "c.csv"')
    with pytest.raises(ScenarioError, match=r"c\.csv:3: not numbers"):
        load_scenario(write(tmp_path, text))


def test_ice_runs_when_allowed(tmp_path):
    text = GOOD.replace('name = "dry"', 'name = "ice"\nallow_outside_prior = true')
    s = load_scenario(write(tmp_path, text))
    assert s.surfaces.surface_at(0).tyre.D == 0.1


FAULT = """
[[fault]]
kind = "drop"
target = "WHEEL_SPEEDS"
start_s = 5.0
duration_s = 0.5
rate = 0.5
"""


def test_faults_are_read_with_their_parameters(tmp_path):
    s = load_scenario(write(tmp_path, GOOD + FAULT))
    (f,) = s.faults
    assert (f.kind, f.target, f.start_ns, f.end_ns) == ("drop", "WHEEL_SPEEDS", 5e9, 5.5e9)
    assert f.params == {"rate": 0.5}
    defaults = load_scenario(
        write(tmp_path, GOOD + '[[fault]]\nkind = "gnss_outage"\nstart_s = 1\nduration_s = 2\n')
    )
    assert defaults.faults[0].target == "GNSS_SPEED"


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (('kind = "drop"', 'kind = "melt"'), r"fault\[0\].kind = 'melt': allowed kinds are"),
        (("rate = 0.5", "rate = 1.5"), r"fault\[0\].rate = 1.5 must be in \[0.0, 1.0\]"),
        (("rate = 0.5", "rate = 0.0"), r"fault\[0\].rate = 0 drops nothing"),
        (("rate = 0.5", 'rate = "half"'), r"fault\[0\].rate = 'half' must be a number"),
        (("rate = 0.5", "jump = 3"), r"unknown key 'jump' for kind 'drop'; allowed: kind"),
        (('target = "WHEEL_SPEEDS"', 'target = "MCU_STATUS"'), "kind 'drop' acts on"),
        (("start_s = 5.0\n", ""), r"fault\[0\].start_s is missing"),
        (("duration_s = 0.5", "duration_s = 0.0"), r"duration_s = 0.0 must be in \(0, 3600\] s"),
        (("duration_s = 0.5", "duration_s = 1e300"), r"duration_s = 1e\+300 must be in \(0, 3600"),
        (("start_s = 5.0", "start_s = -1.0"), r"fault\[0\].start_s = -1.0 must be in 0..3600 s"),
        (("start_s = 5.0", "start_s = 500.0"), r"fault\[0\].start_s = 500.0 is not before"),
    ],
)
def test_bad_faults_name_the_key_and_the_range(tmp_path, change, message):
    old, new = change
    text = GOOD + FAULT
    assert old in text
    with pytest.raises(ScenarioError, match=message):
        load_scenario(write(tmp_path, text.replace(old, new, 1)))


def test_faults_that_need_the_dbc_are_checked_when_the_bench_starts(tmp_path):
    from sim_bench.bus_link import BusOptions
    from sim_bench.nodes import BenchSetupError
    from sim_bench.runner import run_on_bus

    bad = FAULT.replace('kind = "drop"', 'kind = "out_of_range"').replace(
        "rate = 0.5", 'signal = "NO_SUCH"'
    )
    scenario = load_scenario(write(tmp_path, GOOD + bad))
    with pytest.raises(BenchSetupError, match="signal = 'NO_SUCH' is not in WHEEL_SPEEDS"):
        run_on_bus(scenario, BusOptions())


def test_the_ecu_messages_a_drop_may_target_are_every_message_the_ecu_sends():
    from sim_bench.faults import ECU_MESSAGES, SENSOR_MESSAGES
    from tval_ecu.can.dbc import load_database

    db = load_database()
    assert {db[name].spec.frame_id for name in ECU_MESSAGES} == db.ids_sent_by("TVAL_ECU")
    assert {db[name].spec.frame_id for name in SENSOR_MESSAGES} <= db.ids_received_by("TVAL_ECU")


def test_duration_and_seed_limits_name_the_option_and_the_range():
    assert check_duration_s(MIN_DURATION_S, "--duration") == 0.1
    assert check_duration_s(MAX_DURATION_S, "--duration") == 3600.0
    for bad in (0.0, 0.099, -1.0, 3600.1, float("inf"), float("nan"), 1e300):
        with pytest.raises(ScenarioError, match=r"^--duration .* must be a finite number"):
            check_duration_s(bad, "--duration")
    with pytest.raises(ScenarioError, match="--duration '1' must be a number of seconds"):
        check_duration_s("1", "--duration")
    assert check_seed(0, "--seed") == 0 and check_seed(2**63 - 1, "--seed") == 2**63 - 1
    for bad_seed in (-1, 2**63, True, 1.5):
        with pytest.raises(ScenarioError, match=r"^--seed .* must be an integer in 0\.\."):
            check_seed(bad_seed, "--seed")


def test_unparseable_scenario_files_are_one_line_errors(tmp_path):
    deep = tmp_path / "deep.toml"
    deep.write_text("a = " + "[" * 5000 + "]" * 5000 + "\n")
    with pytest.raises(ScenarioError, match=r"deep.toml: not valid TOML: nested too deeply"):
        load_scenario(deep)
    tiny = GOOD + "\n[sensors]\ngnss_rate_hz = 1e-300\n"
    with pytest.raises(ScenarioError, match=r"gnss_rate_hz = 1e-300 Hz gives a period of inf"):
        load_scenario(write(tmp_path, tiny))
