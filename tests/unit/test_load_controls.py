"""model.io.cli.load_controls: the controls of `gaitopt simulate --controls` from an .npy or a
run's result.json (its "x", the same floats bit for bit), and clear errors naming the file."""
from __future__ import annotations

import json

import numpy as np
import pytest

from model.configtools import ConfigError
from model.io.cli import load_controls


def test_a_result_json_gives_its_x_bit_for_bit(tmp_path):
    x = np.random.default_rng(3).random(810)
    (tmp_path / "result.json").write_text(json.dumps({"success": True, "x": x.tolist()}))
    np.save(tmp_path / "x.npy", x)
    got = load_controls(str(tmp_path / "result.json"), 810)
    assert got.dtype == np.float64 and got.tobytes() == x.tobytes()
    assert load_controls(str(tmp_path / "x.npy"), 810).tobytes() == x.tobytes()


@pytest.mark.parametrize("text, says", [
    ("{", "not a readable JSON file"),
    (json.dumps({"success": True}), 'under "x"'),
    (json.dumps({"x": ["a"] * 810}), 'under "x"'),
    (json.dumps({"x": [0.5] * 809}), "shape (810,)"),
    (json.dumps({"x": [0.5] * 809 + [1.5]}), "first bad index 809"),
])
def test_a_bad_result_json_is_refused_naming_the_file(tmp_path, text, says):
    (tmp_path / "result.json").write_text(text)
    with pytest.raises(ConfigError, match="result.json") as err:
        load_controls(str(tmp_path / "result.json"), 810)
    assert says in str(err.value)
    with pytest.raises(ConfigError, match="not found"):
        load_controls(str(tmp_path / "missing.json"), 810)
