"""scripts/timed_entry.py: the scripted reach at every phase of a periodic motion, in the MuJoCo-C twin."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def timed_entry():
    spec = importlib.util.spec_from_file_location("timed_entry", ROOT / "scripts" / "timed_entry.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_longest_wait_is_read_round_the_period(timed_entry) -> None:
    good = np.array([True, False, False, True, False])  # every 2 steps: gaps of 3 and 2 tries, cyclic
    assert timed_entry.longest_wait(good, 2) == 4  # from the try after index 0, two misses to index 3
    assert timed_entry.longest_wait(np.array([False, True, False, False]), 1) == 3  # round the end
    assert timed_entry.longest_wait(np.zeros(4, bool), 1) is None


def test_the_orbit_has_phases_that_collide_and_phases_that_arrive(timed_entry, tmp_path: Path) -> None:
    """Eight phases of the orbit (one every 30 of its 236 steps): the straight reach arrives in about 42
    steps from each, some collide on the way (its path crosses the goal pose) and some arrive clean; the
    record holds every try."""
    out = tmp_path / "timed_entry.json"
    assert timed_entry.main(["--variants", "orbit", "--every", "30", "--json", str(out)]) == 0
    record = json.loads(out.read_text())
    (orbit,) = record["variants"]
    assert (orbit["variant"], orbit["period_steps"], orbit["phases"]) == ("orbit", 236, 8)
    tries = orbit["tries"]
    assert [t["wait"] for t in tries] == list(range(0, 236, 30))
    assert 35 <= orbit["reach_steps_median"] <= 50
    assert any(t["collision_steps"] > 0 for t in tries)
    assert 0 < orbit["arrive_collision_free"] < 1


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--variants", "spiral"], "unknown variant"),
        (["--variants", "random_bounce"], "no period"),
        (["--every", "0"], "--every"),
    ],  # fmt: skip
)
def test_bad_arguments_are_one_line_errors(timed_entry, argv, message, capsys) -> None:
    with pytest.raises(SystemExit) as exit_info:
        timed_entry.main(argv)
    assert exit_info.value.code == 2
    assert message in capsys.readouterr().err
