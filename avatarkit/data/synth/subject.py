"""Writes a synthetic subject in the nersemble layout, rendered by the mesh rasterizer.

The subject is a body model posed by a smooth sequence, textured by a solid texture
on its canonical surface, seen by a ring of cameras. Everything is deterministic from
the seed: the same arguments write byte-identical files.
"""

from __future__ import annotations

import json
import shutil
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from avatarkit.body_models.base import BodyModel
from avatarkit.data.images import write_mask, write_rgba
from avatarkit.data.nersemble import opencv_w2c_to_opengl_c2w
from avatarkit.data.synth import appearance, motion
from avatarkit.data.synth.cameras import Rig, make_rig
from avatarkit.data.synth.mesh_raster import Fragments, render_rgba
from avatarkit.errors import AvatarkitError

#: Bump whenever generated files change, so cached subjects are made again.
GENERATOR_VERSION = 2

KINDS = {"head": "flame", "body": "smpl"}
DEFAULT_CAMERAS = {"head": 10, "body": 12}
DEFAULT_FRAMES = 32
SUPERSAMPLE = 4
#: Resolution at which texture features are "a few pixels" wide.
TEXEL_RESOLUTION = 128


@dataclass
class Posed:
    """A body model's sequence and its canonical surface.

    Attributes:
        params: smplx-named parameters per timestep, float32. {name: [T, ...]}
        vertices: posed vertices. [T, V, 3]
        canonical: rest-pose vertices with the subject's shape. [V, 3]
        faces: triangles. [F, 3]
    """

    params: dict[str, np.ndarray]
    vertices: np.ndarray
    canonical: np.ndarray
    faces: np.ndarray


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals, flipped as a whole to point outwards. [V, 3]"""
    tri = vertices[faces]  # [F, 3, 3]
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # [F, 3]
    normals = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(normals, faces[:, k], fn)
    normals /= np.linalg.norm(normals, axis=-1, keepdims=True).clip(1e-12)
    # Model files wind their triangles either way; outward means away from the centroid.
    if (normals * (vertices - vertices.mean(0))).sum() < 0:
        normals = -normals
    return normals


def pose_sequence(model: BodyModel, kind: str, n_frames: int, seed: int) -> Posed:
    """Runs the body model over the subject's motion.

    Args:
        model: an avatarkit FLAME or SMPL body model.
        kind: "head" or "body".
        n_frames: timesteps.
        seed: subject seed.
    """
    if kind == "head":
        params = motion.head_sequence(n_frames, model.num_betas, model.num_expression, seed)
    else:
        with torch.no_grad():
            rest_joints = model().joints[0, :24].double().numpy()  # [24, 3]
        params = motion.body_sequence(n_frames, model.num_betas, seed, rest_joints)
    params = {k: v.astype(np.float32) for k, v in params.items()}
    with torch.no_grad():
        out = model(**{k: torch.from_numpy(v) for k, v in params.items()})  # cpu: synthetic data generation runs the body model on the CPU
        rest = model(betas=torch.from_numpy(params["betas"][:1]))  # cpu: synthetic data generation runs the body model on the CPU
    return Posed(
        params=params,
        vertices=out.vertices.double().numpy(),
        canonical=rest.vertices[0].double().numpy(),
        faces=model.faces.cpu().numpy().astype(np.int64),
    )


class Texture:
    """Colour at the canonical surface points that fragments hit.

    Args:
        posed: the subject's canonical surface.
        regions: appearance region code per vertex. [V]
        app: palette and constants.
    """

    def __init__(self, posed: Posed, regions: np.ndarray, app: appearance.Appearance):
        self.faces = posed.faces
        self.attributes = np.concatenate([posed.canonical, vertex_normals(posed.canonical, posed.faces)], -1)  # [V, 6]
        self.regions = regions
        self.app = app
        lo, hi = posed.canonical.min(0), posed.canonical.max(0)
        self.centre = 0.5 * (lo + hi)

    def __call__(self, frags: Fragments) -> np.ndarray:
        """RGB at every subpixel (black off the mesh). [H, W, 3]"""
        return appearance.shade_fragments(self.app, frags.face, frags.bary, self.faces, self.attributes, self.regions, self.centre)


def eye_geometry(canonical: np.ndarray, regions: np.ndarray) -> tuple[np.ndarray | None, float]:
    """Eyeball centres [2, 3] (left at +x first) and mean radius, from the eye-region vertices.

    Spheres are fitted by least squares, so eyeball meshes that are only the visible
    cap still give the true centre.
    """
    eye = canonical[regions == appearance.EYE]
    mid = canonical[:, 0].mean()
    sides = [eye[eye[:, 0] >= mid], eye[eye[:, 0] < mid]]
    if any(len(s) < 4 for s in sides):
        return None, 0.0
    centres, radii = [], []
    for points in sides:
        # |p|^2 = 2 c.p + (r^2 - |c|^2) is linear in c and the constant.
        A = np.concatenate([2 * points, np.ones((len(points), 1))], -1)  # [N, 4]
        sol = np.linalg.lstsq(A, (points**2).sum(-1), rcond=None)[0]
        centres.append(sol[:3])
        radii.append(np.sqrt(max(sol[3] + sol[:3] @ sol[:3], 0.0)))
    return np.stack(centres), float(np.mean(radii))


def model_regions(model_path: Path, canonical: np.ndarray, kind: str) -> np.ndarray:
    """Appearance region per vertex: the file's ``avatarkit_regions`` labels, or guessed.

    Files without labels (official ones) get regions from height alone: hair on top
    and, for heads, over the back; clothing over the body's middle.

    Returns:
        Region codes of :mod:`appearance`. [V]
    """
    from avatarkit.body_models.regions import REGIONS, REGIONS_KEY

    labels = _read_key(model_path, REGIONS_KEY)
    if labels is not None and len(labels) == len(canonical):
        by_label = {label: appearance.REGION_NAMES.get(name, appearance.SKIN) for name, label in REGIONS.items()}
        return np.array([by_label.get(int(v), appearance.SKIN) for v in labels], np.int64)
    lo, hi = canonical.min(0), canonical.max(0)
    rel = (canonical - lo) / np.maximum(hi - lo, 1e-9)  # [V, 3] in 0..1 over the bounding box
    codes = np.full(len(canonical), appearance.SKIN, np.int64)
    if kind == "head":
        codes[(rel[:, 1] > 0.8) | ((rel[:, 1] > 0.45) & (rel[:, 2] < 0.35))] = appearance.HAIR
    else:
        codes[(rel[:, 1] > 0.12) & (rel[:, 1] < 0.78)] = appearance.CLOTHING
        codes[rel[:, 1] > 0.95] = appearance.HAIR
    return codes


def _read_key(path: Path, key: str) -> np.ndarray | None:
    """One array of a model file, None when the file does not have it."""
    if path.suffix == ".npz":
        with np.load(path, allow_pickle=False) as data:
            return np.asarray(data[key]) if key in data.files else None
    from avatarkit.safe_io.pickles import load_pickle

    value = load_pickle(path).get(key)
    return None if value is None else np.asarray(value)


def prepare_model(folder: Path, kind: str, variant: str) -> Path:
    """Puts the subject's body-model file into ``folder`` and returns its path.

    Args:
        folder: the subject's ``body_model/`` folder.
        kind: "head" (FLAME) or "body" (SMPL).
        variant: "default" copies ``default_model_file`` (Anny-derived where the anny
            package is installed), "procedural" writes the small procedural model.
    """
    from avatarkit.body_models import files

    model = KINDS[kind]
    folder.mkdir(parents=True, exist_ok=True)
    if variant == "procedural":
        path = folder / f"{model}.npz"
        (files.write_flame if model == "flame" else files.write_smpl)(path, variant="procedural", fmt="npz", seed=0)
        return path
    if variant != "default":
        raise AvatarkitError(f"synth variant '{variant}': expected 'default' or 'procedural'")
    source = Path(files.default_model_file(model))
    path = folder / f"{model}{source.suffix}"
    shutil.copyfile(source, path)
    return path


def _param_file(kind: str, params: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """One timestep's parameters under the file keys the nersemble format reads."""
    if kind == "body":
        return {k: params[k] for k in ("betas", "global_orient", "body_pose", "transl")}
    return {
        "translation": params["transl"][None],
        "rotation": params["global_orient"][None],
        "neck_pose": params["neck_pose"][None],
        "jaw_pose": params["jaw_pose"][None],
        "eyes_pose": np.concatenate([params["leye_pose"], params["reye_pose"]])[None],
        "shape": params["betas"],
        "expr": params["expression"][None],
    }


def _frame_entry(rig: Rig, camera: int, timestep: int, resolution: int, param_path: str, kind: str) -> dict:
    name = f"{timestep:05d}_{camera:02d}.png"
    K = rig.K[camera]
    return {
        "file_path": f"images/{name}",
        "fg_mask_path": f"fg_masks/{name}",
        "transform_matrix": opencv_w2c_to_opengl_c2w(rig.w2c[camera]).tolist(),
        "camera_angle_x": float(2 * np.arctan(0.5 * resolution / K[0, 0])),
        "fl_x": float(K[0, 0]),
        "fl_y": float(K[1, 1]),
        "cx": float(K[0, 2]),
        "cy": float(K[1, 2]),
        "w": resolution,
        "h": resolution,
        "timestep_index": timestep,
        "camera_index": camera,
        f"{KINDS[kind]}_param_path": param_path,
    }


def _write_params(out: Path, kind: str, posed: Posed) -> list[str]:
    """Per-timestep and canonical parameter files; returns the per-timestep paths."""
    model = KINDS[kind]
    (out / f"{model}_param").mkdir(parents=True, exist_ok=True)
    paths = []
    for t in range(len(posed.vertices)):
        rel = f"{model}_param/{t:05d}.npz"
        np.savez(out / rel, **_param_file(kind, {k: v[t] for k, v in posed.params.items()}))
        paths.append(rel)
    rest = {k: (v[0] if k == "betas" else np.zeros_like(v[0])) for k, v in posed.params.items()}
    np.savez(out / f"canonical_{model}_param.npz", **_param_file(kind, rest))
    return paths


def rig_and_texture(kind: str, posed: Posed, regions: np.ndarray, seed: int, resolution: int,
                    n_cameras: int) -> tuple[Rig, Texture]:
    """The camera ring framing the whole sequence, and the subject's texture.

    Args:
        kind: "head" or "body".
        posed: the sequence and canonical surface.
        regions: appearance region code per vertex. [V]
        seed: appearance seed.
        resolution: image width and height.
        n_cameras: number of cameras.
    """
    centre = 0.5 * (posed.vertices.reshape(-1, 3).min(0) + posed.vertices.reshape(-1, 3).max(0))
    radius = float(np.linalg.norm(posed.vertices - centre, axis=-1).max())
    rig = make_rig(kind, centre, radius, n_cameras, resolution)
    eye_centres, eye_radius = eye_geometry(posed.canonical, regions)
    extent = float((posed.canonical.max(0) - posed.canonical.min(0)).max())
    app = appearance.make_appearance(seed, extent / TEXEL_RESOLUTION, eye_centres, eye_radius)
    return rig, Texture(posed, regions, app)


def write_subject(out: Path, kind: str, posed: Posed, regions: np.ndarray, seed: int, resolution: int, n_cameras: int) -> Path:
    """Renders and writes every split of a posed subject into ``out``.

    The last quarter of the timesteps (at least one, given two) is the test split
    (novel poses, all cameras); about one camera in five is the val split (novel views,
    training timesteps).

    Args:
        out: subject folder (created).
        kind: "head" or "body".
        posed: the sequence and canonical surface.
        regions: appearance region code per vertex. [V]
        seed: appearance seed.
        resolution: image width and height.
        n_cameras: number of cameras.
    """
    T = len(posed.vertices)
    n_test = max(1, T // 4) if T >= 2 else 0
    rig, texture = rig_and_texture(kind, posed, regions, seed, resolution, n_cameras)
    param_paths = _write_params(out, kind, posed)
    train_t, test_t = range(T - n_test), range(T - n_test, T)
    splits = {
        "train": [(t, c) for t in train_t for c in rig.train],
        "val": [(t, c) for t in train_t for c in rig.val],
        "test": [(t, c) for t in test_t for c in range(n_cameras)],
    }
    for split, pairs in splits.items():
        entries = []
        for t, c in pairs:
            entry = _frame_entry(rig, c, t, resolution, param_paths[t], kind)
            rgba = render_rgba(posed.vertices[t], posed.faces, rig.K[c], rig.w2c[c], resolution, resolution, texture, SUPERSAMPLE)
            write_rgba(out / entry["file_path"], rgba)
            write_mask(out / entry["fg_mask_path"], rgba[..., 3])
            entries.append(entry)
        (out / f"transforms_{split}.json").write_text(json.dumps({"frames": entries}, indent=1))
    return out


def make_subject(
    out_dir: str | Path,
    kind: str = "head",
    seed: int = 0,
    resolution: int = 128,
    n_cameras: int | None = None,
    n_frames: int | None = None,
    variant: str = "default",
) -> Path:
    """Generates a synthetic subject in the nersemble layout, with its body model.

    Args:
        out_dir: folder to write (created; existing files are overwritten).
        kind: "head" (FLAME) or "body" (SMPL).
        seed: makes shape, motion and appearance.
        resolution: image width and height in pixels.
        n_cameras: cameras in the ring (10 for heads, 12 for bodies by default).
        n_frames: timesteps (32 by default); the last quarter is the test split.
        variant: "default" (the default model file) or "procedural" (small, fast).

    Returns:
        ``out_dir``, holding ``transforms_{train,val,test}.json``, ``images/``,
        ``fg_masks/``, per-timestep parameters and ``body_model/``.
    """
    if kind not in KINDS:
        raise AvatarkitError(f"synth kind '{kind}': expected one of {sorted(KINDS)}")
    n_cameras = DEFAULT_CAMERAS[kind] if n_cameras is None else int(n_cameras)
    n_frames = DEFAULT_FRAMES if n_frames is None else int(n_frames)
    if n_cameras < 1 or n_frames < 1 or resolution < 8:
        raise AvatarkitError(f"synth: n_cameras={n_cameras}, n_frames={n_frames}, resolution={resolution}; expected ≥1, ≥1, ≥8")
    from avatarkit.body_models import build

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    model_path = prepare_model(out / "body_model", kind, variant)
    model = build(KINDS[kind], model_path=str(model_path))
    posed = pose_sequence(model, kind, n_frames, seed)
    regions = model_regions(model_path, posed.canonical, kind)
    return write_subject(out, kind, posed, regions, seed, resolution, n_cameras)
