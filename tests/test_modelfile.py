"""runtime/modelfile.py: the one on-disk format of what the project learns (recogniser model, learning state)."""

from __future__ import annotations

import zipfile

import numpy as np
import pytest

from protege.runtime import modelfile
from protege.runtime.modelfile import ModelFileError


def test_round_trip_keeps_header_and_arrays_and_leaves_no_temporary(tmp_path):
    path = tmp_path / "state.npz"
    arrays = {"w": np.arange(6, dtype=float).reshape(2, 3), "n": np.array([1, 2, 3], dtype=np.int64)}
    modelfile.save(path, "protege-test", 3, {"names": ["a", "b"], "rate": 0.5}, arrays)
    header, back = modelfile.load(path, "protege-test", 3, required=("w",))
    assert header == {"names": ["a", "b"], "rate": 0.5}  # the format's own keys are not handed back
    assert set(back) == {"w", "n"} and np.array_equal(back["w"], arrays["w"]) and back["n"].dtype == np.int64
    assert not (tmp_path / "state.npz.tmp").exists()


def test_what_a_writer_may_not_store(tmp_path):
    with pytest.raises(ValueError, match="reserved"):
        modelfile.save(tmp_path / "x.npz", "f", 1, {"version": 2}, {})
    with pytest.raises(ValueError, match="objects"):
        modelfile.save(tmp_path / "x.npz", "f", 1, {}, {"o": np.array([{"a": 1}], dtype=object)})
    assert not (tmp_path / "x.npz").exists()


def test_every_bad_file_is_a_model_file_error_naming_it(tmp_path):
    good = tmp_path / "good.npz"
    modelfile.save(good, "fmt", 1, {}, {"a": np.ones(4)})
    np.save(tmp_path / "bare.npy", np.ones(3))
    (tmp_path / "junk.npz").write_bytes(b"junk")
    tampered = tmp_path / "tampered.npz"
    with zipfile.ZipFile(good) as zin, zipfile.ZipFile(tampered, "w") as zout:
        for item in zin.infolist():
            data = zin.read(item.filename)
            if item.filename == "a.npy":
                data = data[:-8] + np.float64(2.0).tobytes()
            zout.writestr(item.filename, data)
    cases = {
        (tmp_path / "missing.npz", "fmt", 1, ()): "no such file",
        (tmp_path / "bare.npy", "fmt", 1, ()): "bare array",
        (tmp_path / "junk.npz", "fmt", 1, ()): "corrupt",
        (good, "other", 1, ()): "not a other file",
        (good, "fmt", 2, ()): "version 1",
        (good, "fmt", 1, ("b",)): "missing ['b']",
        (tampered, "fmt", 1, ()): "checksum",
    }
    for (path, fmt, version, required), words in cases.items():
        with pytest.raises(ModelFileError) as err:
            modelfile.load(path, fmt, version, required)
        assert str(path) in str(err.value) and words in str(err.value), str(err.value)
        assert err.value.path == path and words in err.value.reason
