"""Model pickles load without chumpy and without running code; bad files say what is wrong."""

from __future__ import annotations

import io
import os
import pickle
import pickletools

import numpy as np
import pytest
import scipy.sparse

from avatarkit.body_models import build
from avatarkit.body_models.model_file import load_model_file
from avatarkit.body_models.pickles import load_pickle
from avatarkit.errors import AvatarkitError


class _Payload:
    def __init__(self, marker: str):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


def test_code_executing_pickle_is_refused(tmp_path):
    marker = tmp_path / "pwned"
    path = tmp_path / "evil.pkl"
    path.write_bytes(pickle.dumps({"v_template": _Payload(str(marker))}, protocol=2))
    with pytest.raises(AvatarkitError) as err:
        build("flame", model_path=str(path))
    message = str(err.value)
    assert str(path) in message and "refused to load class" in message
    assert ("posix.system" in message) or ("os.system" in message)
    assert not marker.exists()


@pytest.mark.parametrize("module,name", [("builtins", "eval"), ("subprocess", "Popen"), ("numpy", "load")])
def test_other_globals_are_refused(tmp_path, module, name):
    path = tmp_path / "global.pkl"
    path.write_bytes(b"\x80\x02c" + f"{module}\n{name}\n".encode() + b"q\x00.")
    with pytest.raises(AvatarkitError, match=f"refused to load class {module}.{name}"):
        load_pickle(path)


def test_official_style_pickle_loads_without_chumpy(flame_files):
    raw = flame_files["pkl"].read_bytes()
    ops = {(op.name, arg) for op, arg, _ in pickletools.genops(io.BytesIO(raw)) if op.name == "GLOBAL"}
    assert ("GLOBAL", "chumpy.ch Ch") in ops and ("GLOBAL", "scipy.sparse.csc csc_matrix") in ops
    data = load_pickle(flame_files["pkl"])
    assert isinstance(data["shapedirs"], np.ndarray) and scipy.sparse.issparse(data["J_regressor"])
    npz = np.load(flame_files["npz"])
    np.testing.assert_array_equal(data["shapedirs"], npz["shapedirs"])


def test_chumpy_expression_objects_are_data_only(tmp_path):
    """Other chumpy classes (``chumpy.reordering.*``) load as inert stand-ins."""
    path = tmp_path / "ch.pkl"
    body = b"\x80\x02}q\x00U\x01aq\x01cchumpy.reordering\nSelect\nq\x02)\x81q\x03}q\x04U\x01xq\x05K\x07sbs."
    path.write_bytes(body)
    assert load_pickle(path) == {"a": 7}


def test_plain_re_saved_pickle_loads(tmp_path, flame_files):
    path = tmp_path / "plain.pkl"
    with open(path, "wb") as f:
        pickle.dump(dict(np.load(flame_files["npz"])), f)
    assert build("flame", model_path=str(path)).num_vertices == build("flame", model_path=str(flame_files["npz"])).num_vertices


def _npz_without(tmp_path, source, drop=(), **replace):
    data = {k: v for k, v in np.load(source).items() if k not in drop}
    data.update(replace)
    path = tmp_path / "broken.npz"
    np.savez(path, **data)
    return path


def test_missing_key_names_file_and_key(tmp_path, smpl_files):
    path = _npz_without(tmp_path, smpl_files["npz"], drop=("posedirs",))
    with pytest.raises(AvatarkitError, match=r"broken\.npz: missing key\(s\) \['posedirs'\]"):
        load_model_file(path, 24)


def test_wrong_shape_names_key_expected_and_found(tmp_path, smpl_files):
    weights = np.load(smpl_files["npz"])["weights"]
    path = _npz_without(tmp_path, smpl_files["npz"], weights=weights[:, :20])
    V = weights.shape[0]
    with pytest.raises(AvatarkitError) as err:
        build("smpl", model_path=str(path))
    assert f"broken.npz: key 'weights' must have shape [{V}, 24], found [{V}, 20]" in str(err.value)


def test_flame_file_given_to_smpl_is_refused(flame_files):
    with pytest.raises(AvatarkitError, match=r"key 'posedirs' must have shape \[\d+, 3, 207\], found \[\d+, 3, 36\]"):
        build("smpl", model_path=str(flame_files["npz"]))


def test_object_arrays_in_npz_are_refused(tmp_path, smpl_files):
    path = _npz_without(tmp_path, smpl_files["npz"], extra=np.array([{"a": 1}], dtype=object))
    with pytest.raises(AvatarkitError, match="broken.npz"):
        load_model_file(path, 24)


def test_missing_file_and_folder(tmp_path):
    with pytest.raises(AvatarkitError, match="model file not found"):
        build("flame", model_path=str(tmp_path / "nope.pkl"))
    with pytest.raises(AvatarkitError, match="no smpl model file in this folder"):
        build("smpl", model_path=str(tmp_path))
