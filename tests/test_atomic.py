"""geonav.io.atomic: outputs appear only when complete; a failure keeps the previous file and no temporary."""
import os

import pytest

from geonav.errors import InputError
from geonav.io.atomic import atomic_path, refuse_overwrite, write_bytes_atomic


def test_atomic_path_keeps_the_previous_file_on_failure(tmp_path):
    p = tmp_path / "x.png"
    p.write_bytes(b"old")
    with pytest.raises(RuntimeError):
        with atomic_path(p) as tmp:
            assert tmp.endswith(".tmp.png") and os.path.dirname(tmp) == str(tmp_path)
            open(tmp, "wb").write(b"new, half")
            raise RuntimeError("boom")
    assert p.read_bytes() == b"old" and os.listdir(tmp_path) == ["x.png"]
    with atomic_path(p) as tmp:
        open(tmp, "wb").write(b"new")
    assert p.read_bytes() == b"new"


def test_a_missing_output_folder_is_refused(tmp_path):
    with pytest.raises(InputError, match="does not exist"):
        with atomic_path(tmp_path / "missing" / "x.tif"):
            pass
    assert os.listdir(tmp_path) == []


def test_write_bytes_atomic(tmp_path):
    write_bytes_atomic(tmp_path / "a.bin", b"abc")
    assert (tmp_path / "a.bin").read_bytes() == b"abc" and os.listdir(tmp_path) == ["a.bin"]


def test_refuse_overwrite_names_the_parameter(tmp_path):
    img = tmp_path / "img.tif"
    img.write_bytes(b"x")
    with pytest.raises(InputError, match="`probs_path` .* would overwrite the input image") as exc:
        refuse_overwrite({"probs_path": img}, {"the input image": img})
    assert exc.value.param == "probs_path"
    with pytest.raises(InputError, match="`probs_path` and `cost_path` both name") as exc:
        refuse_overwrite({"probs_path": tmp_path / "o.tif", "cost_path": tmp_path / "o.tif"}, {})
    assert exc.value.param == "cost_path"
