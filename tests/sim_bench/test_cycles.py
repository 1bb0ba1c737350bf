import pytest

from sim_bench.cycles import CycleError, builtin_cycle, eudc, load_cycle_csv


def test_eudc_matches_published_figures():
    c = eudc()
    assert c.duration_s == 400.0
    assert c.distance_m() / 1000 == pytest.approx(6.955, abs=0.001)
    accels = [c.accel_at(t + 0.5) for t in range(400)]
    assert max(accels) == pytest.approx(0.833, abs=0.001)
    assert min(accels) == pytest.approx(-1.389, abs=0.001)
    assert c.speed_at(340.0) == pytest.approx(120 / 3.6)


def test_offset_shifts_every_speed():
    c = eudc().with_offset(2.0)
    assert c.speed_at(0.0) == 2.0
    assert c.speed_at(340.0) == pytest.approx(120 / 3.6 + 2.0)
    assert c.accel_at(30.0) == eudc().accel_at(30.0)
    with pytest.raises(CycleError, match="negative"):
        eudc().with_offset(-1.0)


def test_from_time_starts_the_cycle_later():
    c = eudc().with_offset(2.0)
    late = c.from_time(22.5)
    assert late.t_s[0] == 0.0 and late.duration_s == pytest.approx(400.0 - 22.5)
    for t in (0.0, 0.1, 2.5, 3.0, 100.0, 377.5):
        assert late.speed_at(t) == pytest.approx(c.speed_at(t + 22.5))
        assert late.accel_at(t) == pytest.approx(c.accel_at(t + 22.5))
    # Left out: 20 s at 2 m/s, then 2.5 s of the ramp to 15 km/h + 2 m/s (half of it).
    skipped_m = 20.0 * 2.0 + 2.5 * (2.0 + (2.0 + 0.5 * 15 / 3.6)) / 2
    assert late.distance_m() == pytest.approx(c.distance_m() - skipped_m)
    assert c.from_time(0.0) is c
    assert c.from_time(25.0).t_s[:2] == (0.0, 2.0)  # 25 s is a breakpoint: no duplicate
    for bad in (-1.0, 400.0, float("nan")):
        with pytest.raises(CycleError, match=r"start_s = .* must lie in \[0, 400.0\)"):
            c.from_time(bad)


def test_tables_load_and_nedc_ends_with_eudc():
    nedc = builtin_cycle("nedc")
    wltc = builtin_cycle("WLTC3b")
    assert nedc.duration_s == 1179 and wltc.duration_s == 1800  # 1180 and 1801 samples at 1 Hz
    assert nedc.distance_m() / 1000 == pytest.approx(11.0, abs=0.1)
    assert wltc.distance_m() / 1000 == pytest.approx(23.27, abs=0.05)
    e = eudc()
    for t in (10.0, 90.0, 150.0, 230.0, 300.0, 340.0, 395.0):  # plateaus
        assert nedc.speed_at(780.0 + t) == pytest.approx(e.speed_at(t), abs=0.3)


def test_unknown_builtin_cycle_lists_the_allowed_ones():
    with pytest.raises(CycleError, match="EUDC, NEDC, WLTC3b"):
        builtin_cycle("FTP75")


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("time,speed\n0,0\n1,1\n", "header"),
        ("t_s,speed_kmh\n0,0\n1,abc\n", ":3: not numbers"),
        ("t_s,speed_kmh\n0,0\n1,5\n1,6\n", ":4: t_s = 1.0 does not increase"),
        ("t_s,speed_kmh\n0,0\n1,-5\n", ":3: speed_kmh = -5.0"),
        ("t_s,speed_kmh\n0,0\n1,5,7\n", ":3: expected 2 columns"),
        ("t_s,speed_kmh\n0,0\n", "at least two"),
        ("t_s,speed_kmh\n1,0\n2,5\n", "first t_s must be 0"),
        ("t_s,speed_kmh\n0,0\n1,nan\n", "finite"),
        ("", "empty"),
    ],
)
def test_bad_user_csv_is_refused_with_its_line(tmp_path, text, message):
    f = tmp_path / "c.csv"
    f.write_text(text)
    with pytest.raises(CycleError, match=message):
        load_cycle_csv(f)


def test_user_csv(tmp_path):
    f = tmp_path / "mine.csv"
    f.write_text("t_s,speed_kmh\n0,36\n10,72\n")
    c = load_cycle_csv(f)
    assert c.speed_at(5.0) == pytest.approx(15.0)
    assert c.accel_at(5.0) == pytest.approx(1.0)
    with pytest.raises(CycleError, match="not found"):
        load_cycle_csv(tmp_path / "missing.csv")
