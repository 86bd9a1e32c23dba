"""cli/units.py: one number format per unit; progress counts without exponents."""
import io

from geonav_cli import units


def test_each_unit_has_one_precision_and_groups_thousands():
    assert units.metres(778.114) == "778.1" and units.metres(1258.0) == "1,258.0"  # one column, one precision
    assert units.km(12.3456) == "12.35" and units.seconds(0.7) == "0.7" and units.minutes(12.94) == "12.9"
    assert units.percent(0.123) == "12.3%" and units.percent(1.0) == "100.0%" and units.percent(None) == "n/a"
    assert units.cost(38911.46) == "38,911.5" and units.kilojoules(310.24) == "310.2"
    assert units.km2(1.0347) == "1.035" and units.megabytes(12.54) == "12.5" and units.count(13000) == "13,000"
    assert units.metres(float("nan")) == "n/a" and units.cost(float("inf")) == "inf"
    assert units.metres(-0.01) == "0.0"  # no "-0.0"
    assert units.size_px(1182, 901) == "1182x901 px"  # width first, as GDAL says


def test_progress_counts_never_use_exponents():
    assert units.progress_number(13000, 260000) == "13,000" and units.progress_number(260000.0, 260000.0) == "260,000"
    assert units.progress_number(0.35, 1.06) == "0.35" and units.progress_number(3, 7) == "3"
    assert "e+" not in units.progress_number(1.3e4, 2.6e5)


def test_the_progress_bar_shows_grouped_counts():
    from geonav_cli import options

    bar = options._bar_class()(total=260000, unit="patterns", file=io.StringIO(), bar_format=options.BAR_FORMAT,
                               disable=False)
    bar.n = 13000
    text = str(bar)
    bar.close()
    assert "13,000/260,000 patterns" in text and "e+" not in text and "patterns/s" in text


def test_route_rows_and_battery_line():
    row = units.route_row("all", 1258.04, 38911.46, 778.114, 310.24, 0.0123, 0.5)
    assert row == ["all", "1,258.0", "38,911.5", "13.0", "310.2", "1.2%", "50.0%"]
    assert units.battery_line(310.24, 2880.0, 3600.0, True) == \
        "battery: 310.2 kJ needed of 2,880.0 kJ usable (3,600.0 kJ minus reserve): suffices"
