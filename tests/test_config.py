import numpy as np
import pytest

from geonav.config import MissionProfile
from geonav.io.profiles import load_profile
from geonav.errors import ConfigError


def test_defaults_are_thesis_weights():
    p = load_profile(None)
    assert p.cost.weights == {"building": 30.0, "road": -30.0, "grass": -20.0, "debris": 20.0}
    assert p.cost.c_unknown == 30.0


def test_toml_roundtrip_and_weights_for(tmp_path):
    f = tmp_path / "m.toml"
    f.write_text('[cost]\nc_unknown = 25\nc_min = 2\n[cost.weights]\nwater = 30\ntrack = -30\ntrees = 20\n'
                 '[mobility]\nbattery_kwh = 1.5\n')
    p = load_profile(f)
    assert p.cost.c_min == 2 and p.mobility.battery_kwh == 1.5
    assert np.array_equal(p.cost.weights_for(["trees", "water", "track"]), [20, 30, -30])
    with pytest.raises(ConfigError, match="no weight for class"):
        p.cost.weights_for(["trees", "water", "track", "road"])
    with pytest.raises(ConfigError, match="does not have"):
        p.cost.weights_for(["trees", "water"])


@pytest.mark.parametrize("text, match", [
    ("[cost]\ncmin = 1\n", "unknown key"),
    ("[cost]\nc_min = 0\n", "c_min"),
    ("[mobility]\nspeed_cost = [1, 2]\nspeed_m_s = [1]\n", "differ in length"),
    ("[mobility]\nreserve = 1.5\n", "reserve"),
    ("[cost\n", "not valid TOML"),
])
def test_bad_profiles(tmp_path, text, match):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_profile(f)


def test_missing_profile_file(tmp_path):
    with pytest.raises(ConfigError, match="no such profile"):
        load_profile(tmp_path / "nope.toml")


def test_mobility_interpolation():
    m = MissionProfile().mobility
    assert np.allclose(m.speed_at(np.array([1.0, 30.0, 45.0, 100.0])), [2.0, 1.0, 0.65, 0.3])
