"""The finished pieces of a long stage: reused for the same fingerprint only, checked first."""

from pathlib import Path

import numpy as np
import pytest

from d2bc.errors import D2BCError
from d2bc.evaluate.parts import Parts, piece_key
from d2bc.evaluate.sweep import Checkpoint


def test_a_resumed_stage_measures_only_what_is_missing(tmp_path):
    parts = Parts(tmp_path / "parts", "probe")
    todo = [("a", "fp-a"), ("b", "fp-b")]
    measured = []

    def measure(i):
        measured.append(i)
        return {"rows": [{"x": np.float64(0.25) + i}], "shares": np.eye(2) * i}

    first = list(parts.resume(todo, measure))
    assert measured == [0, 1]
    parts.path("b").unlink()  # as if killed before the second piece was written
    again = list(parts.resume(todo, measure))
    assert measured == [0, 1, 1]
    assert again == first == [{"rows": [{"x": 0.25 + i}], "shares": (np.eye(2) * i).tolist()}
                              for i in (0, 1)]  # fmt: skip


def test_a_piece_from_other_settings_is_refused_before_any_work(tmp_path):
    parts = Parts(tmp_path, "closed-loop probe")
    parts.put("b", "old", {"rows": []})
    measured = []
    with pytest.raises(D2BCError, match=r"b\.json: holds the closed-loop probe of that "
                                        r"checkpoint and town from other weights"):  # fmt: skip
        parts.resume([("a", "new-a"), ("b", "new-b")], lambda i: measured.append(i) or {})
    assert measured == [] and parts.get("b", "old") == {"rows": []}


def test_a_damaged_piece_is_one_error_naming_it(tmp_path):
    (tmp_path / "a.json").write_text('{"fingerprint": "x"')
    with pytest.raises(D2BCError, match=r"a\.json: not valid JSON"):
        Parts(tmp_path, "probe").get("a", "x")
    (tmp_path / "a.json").write_text("[1, 2]")
    with pytest.raises(D2BCError, match="not a piece d2bc wrote"):
        Parts(tmp_path, "probe").get("a", "x")


def test_leftovers_of_a_killed_writer_are_removed(tmp_path):
    (tmp_path / ".a.tmp123.json").write_text("{")
    Parts(tmp_path, "probe")
    assert list(tmp_path.iterdir()) == []


def test_two_run_folders_of_one_name_get_their_own_pieces(tmp_path):
    seed0, seed1 = (Checkpoint("Diffusion-2BC", "diffusion-2bc-0", 8, tmp_path / s / "ckpt")
                    for s in ("s0", "s1"))  # fmt: skip
    assert piece_key(seed0, "Town01").startswith("diffusion-2bc-0-epoch_0008-Town01-")
    assert piece_key(seed0, "Town01") != piece_key(seed1, "Town01")
    assert piece_key(seed0, "Town01") == piece_key(
        Checkpoint("x", "diffusion-2bc-0", 8, Path(tmp_path / "s0" / "." / "ckpt")), "Town01"
    )
