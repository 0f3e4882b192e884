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
from avatarkit.safe_io.pickles import load_pickle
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


def _corrupt_regressor(J: scipy.sparse.csc_matrix, how: str) -> object:
    """``J`` with one field set as a crafted file could declare it (unpickling checks nothing)."""
    J = J.copy()
    if how == "shape":
        J._shape = (24, 10**12)
    elif how == "shape_type":
        J._shape = "24x6890"
    elif how == "index":
        J.indices[0] = 10**9
    elif how == "pointer":
        J.indptr[-1] = 10**9
    elif how == "part":
        J.data = [0.5] * J.nnz
    elif how == "coo_shape":  # a consistent coo matrix whose dense form would take 175 TiB
        J = J.tocoo()
        J._shape = (24, 10**12)
    return J


@pytest.mark.parametrize("how,message", [
    ("shape", "inconsistent sparse matrix"),
    ("shape_type", "shape must be two non-negative integers"),
    ("index", r"inconsistent sparse matrix \(indices must be < 24\)"),
    ("pointer", "inconsistent sparse matrix"),
    ("part", "sparse part 'data' must be a 1-D array of numbers, found list"),
    ("coo_shape", r"declares a sparse \[24, 1000000000000\]"),
])  # fmt: skip
def test_crafted_sparse_regressor_is_refused(tmp_path, smpl_files, how, message):
    """Before the check, a J_regressor index past its shape crashed the process (SIGSEGV in
    scipy's toarray) and a declared shape of 10^12 columns asked for 175 TiB."""
    data = load_pickle(smpl_files["pkl"])
    data["J_regressor"] = _corrupt_regressor(data["J_regressor"], how)
    path = tmp_path / "crafted.pkl"
    path.write_bytes(pickle.dumps(data, protocol=2))
    with pytest.raises(AvatarkitError, match=f"crafted.pkl: key 'J_regressor'.*{message}"):
        load_model_file(path, 24)


def test_missing_file_and_folder(tmp_path):
    with pytest.raises(AvatarkitError, match="model file not found"):
        build("flame", model_path=str(tmp_path / "nope.pkl"))
    with pytest.raises(AvatarkitError, match="no smpl model file in this folder"):
        build("smpl", model_path=str(tmp_path))


# ---------------------------------------------------------------------------------------
# Files written by Python 3: every pickle protocol, as converted (chumpy-free) files circulate.


def _python3_pickle(source, path, protocol: int):
    """The npz's arrays (a scipy sparse regressor, a bytes entry) pickled by Python 3 at ``protocol``."""
    data = dict(np.load(source))
    data["J_regressor"] = scipy.sparse.csc_matrix(data["J_regressor"])
    data["bs_style"], data["note"] = "lbs", b"\x00\xffbytes"  # bytes: _codecs.encode at protocols 0-2
    with open(path, "wb") as f:
        pickle.dump(data, f, protocol=protocol)
    return path


@pytest.mark.parametrize("protocol", range(6))
def test_python3_pickles_of_every_protocol_load(tmp_path, smpl_files, protocol):
    path = _python3_pickle(smpl_files["npz"], tmp_path / f"smpl_p{protocol}.pkl", protocol)
    globals_used = {arg for op, arg, _ in pickletools.genops(io.BytesIO(path.read_bytes())) if op.name == "GLOBAL"}
    if protocol <= 2:
        assert "_codecs encode" in globals_used  # what the files need
    data = load_pickle(path)
    assert data["note"] == b"\x00\xffbytes"
    npz = np.load(smpl_files["npz"])
    for key in ("v_template", "shapedirs", "posedirs", "weights"):
        np.testing.assert_array_equal(data[key], npz[key])
    np.testing.assert_array_equal(data["J_regressor"].toarray(), npz["J_regressor"])


@pytest.mark.parametrize("encoding", ["utf-8", "rot13", "zlib_codec"])
def test_codecs_encode_only_as_latin1(tmp_path, encoding):
    path = tmp_path / "codec.pkl"
    path.write_bytes(b"\x80\x02}q\x00X\x01\x00\x00\x00aq\x01c_codecs\nencode\nq\x02X\x02\x00\x00\x00xyq\x03X"
                     + bytes([len(encoding), 0, 0, 0]) + encoding.encode() + b"q\x04\x86q\x05Rq\x06s.")
    with pytest.raises(AvatarkitError, match=f"codec.pkl: refused _codecs.encode.*{encoding}"):
        load_pickle(path)


def test_codecs_decode_is_refused(tmp_path):
    path = tmp_path / "decode.pkl"
    path.write_bytes(b"\x80\x02c_codecs\ndecode\nq\x00.")
    with pytest.raises(AvatarkitError, match="refused to load class _codecs.decode"):
        load_pickle(path)


def _file_styles(tmp_path, files, kind, protocols):
    """Styles of model file holding the same arrays: npz, official (chumpy) pkl, Python 3 pickles."""
    styles = {"npz": files["npz"], "official_chumpy_pkl": files["pkl"]}
    for protocol in protocols:
        styles[f"python3_protocol_{protocol}"] = _python3_pickle(files["npz"], tmp_path / f"{kind}_p{protocol}.pkl", protocol)
    return styles


def test_float64_matches_smplx_on_every_file_style(tmp_path, smpl_files, flame_files):
    """After ``.double()`` the forward matches smplx's float64 model to 1e-10 whatever the file's style.

    SMPL is tried at every protocol; FLAME (smplx needs its full 400-component space, so
    each copy is large) at 2 and 5, the protocols that take ``_codecs.encode`` and
    ``_frombuffer``.
    """
    import torch
    from smplx_ref import FLAME_SIZES, SMPL_SIZES, random_inputs, smplx_flame, smplx_smpl

    refs = {"smpl": smplx_smpl(smpl_files["npz"], torch.float64),
            "flame": smplx_flame(flame_files["npz"], tmp_path / "smplx", torch.float64)}  # fmt: skip
    sizes = {"smpl": SMPL_SIZES, "flame": FLAME_SIZES}
    joints = {"smpl": 24, "flame": 5}
    for kind, files, protocols in (("smpl", smpl_files, range(6)), ("flame", flame_files, (2, 5))):
        inputs = {k: v.detach() for k, v in random_inputs(sizes[kind], 4, torch.float64).items()}
        ref = refs[kind](**inputs)
        for style, path in _file_styles(tmp_path, files, kind, protocols).items():
            ours = build(kind, model_path=str(path)).double()(**inputs)
            err = max((ours.vertices - ref.vertices).abs().max().item(),
                      (ours.joints - ref.joints[:, : joints[kind]]).abs().max().item())  # fmt: skip
            assert err <= 1e-10, f"{kind} {style}: max error {err:.3g}"
