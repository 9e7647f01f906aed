"""The finished pieces of a long stage: reused for the same fingerprint only, checked first."""

import numpy as np
import pytest

from d2bc.errors import D2BCError
from d2bc.evaluate.parts import Parts


def test_a_resumed_stage_measures_only_what_is_missing(tmp_path):
    parts = Parts(tmp_path / "parts", "probe")
    todo = [(("run-a", 2, "Town01"), "fp-a"), (("run-b", 4, "Town02"), "fp-b")]
    measured = []

    def measure(i):
        measured.append(i)
        return {"rows": [{"x": np.float64(0.25) + i}], "shares": np.eye(2) * i}

    first = list(parts.resume(todo, measure))
    assert measured == [0, 1]
    parts.path("run-b", 4, "Town02").unlink()  # as if killed before the second piece was written
    again = list(parts.resume(todo, measure))
    assert measured == [0, 1, 1]
    assert again == first == [{"rows": [{"x": 0.25 + i}], "shares": (np.eye(2) * i).tolist()}
                              for i in (0, 1)]  # fmt: skip


def test_a_piece_from_other_settings_is_refused_before_any_work(tmp_path):
    parts = Parts(tmp_path, "closed-loop probe")
    parts.put("run-b", 4, "Town02", "old", {"rows": []})
    measured = []
    todo = [(("run-a", 2, "Town01"), "new-a"), (("run-b", 4, "Town02"), "new-b")]
    with pytest.raises(D2BCError, match=r"run-b-epoch_0004-Town02.json: holds the closed-loop "
                                        r"probe of run-b epoch 4 in Town02 from other"):  # fmt: skip
        parts.resume(todo, lambda i: measured.append(i) or {})
    assert measured == [] and parts.get("run-b", 4, "Town02", "old") == {"rows": []}


def test_a_damaged_piece_is_one_error_naming_it(tmp_path):
    (tmp_path / "run-a-epoch_0002-Town01.json").write_text('{"fingerprint": "x"')
    with pytest.raises(D2BCError, match=r"run-a-epoch_0002-Town01\.json: not valid JSON"):
        Parts(tmp_path, "probe").get("run-a", 2, "Town01", "x")
    (tmp_path / "run-a-epoch_0002-Town01.json").write_text("[1, 2]")
    with pytest.raises(D2BCError, match="not a piece d2bc wrote"):
        Parts(tmp_path, "probe").get("run-a", 2, "Town01", "x")


def test_leftovers_of_a_killed_writer_are_removed(tmp_path):
    (tmp_path / ".run-a-epoch_0002-Town01.tmp123.json").write_text("{")
    Parts(tmp_path, "probe")
    assert list(tmp_path.iterdir()) == []
