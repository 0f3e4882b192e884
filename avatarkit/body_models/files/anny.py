"""SMPL- and FLAME-layout model files derived from the Anny body model (CC0 data).

Anny's head topology (4,538 vertices, 64 bones) becomes a FLAME-layout head and its full
body (13,718 vertices, 104 bones) an SMPL-layout body:

* joints: each FLAME/SMPL joint is mapped to a group of Anny bones (``FLAME_GROUPS``,
  ``SMPL_GROUPS``); its skinning weight is the sum of the group's bone weights and its
  rest position is one Anny bone head (or a mean of several).
* ``J_regressor``: per joint, weights over the nearest vertices fitted so that they
  reproduce Anny's bone heads over the template and random shapes.
* shape blendshapes: principal components of random Anny shapes (phenotypes and local
  changes) around the default person, scaled so a coefficient of 1 is one standard
  deviation; components past the rank of that space are zero.
* FLAME expression blendshapes: Anny's ARKit-style facial actions, one per component in
  ``expression_actions`` order (coefficient 1 = the full action), the rest zero. Eye-gaze actions
  are left out: eyeball rotation is FLAME's eye pose.
* ``posedirs`` are zero: Anny has no pose correctives.

Coordinates are converted from Anny's (z up, face towards -y) to SMPL/FLAME's (y up, face
towards +z), metres, the subject's left at +x.
"""

from __future__ import annotations

import importlib.util
import os
from functools import lru_cache
from typing import Any

import numpy as np
import scipy.sparse
import scipy.sparse.csgraph

from avatarkit.body_models.regions import REGIONS
from avatarkit.errors import AvatarkitError
from avatarkit.paths import cache_dir

#: Rotation from Anny's frame to SMPL/FLAME's: (x, y, z) → (x, z, -y).
FRAME = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
SHAPE_SAMPLES = 512
LOCAL_CHANGE_STD = 0.25  # spread of Anny's local changes (range ±1) in the shape samples

#: FLAME joint → (Anny bones whose weights it takes, Anny bones whose mean head is the
#: joint). Bones not listed (the face rig) go to the neck joint, the jaw subtree to the jaw.
FLAME_GROUPS = {
    "global": (["root", "neck01", "neck02"], ["root"]),
    "neck": ([], ["neck03"]),
    "jaw": (["jaw"], ["jaw"]),
    "left_eye": (["eye.L"], ["eye.L"]),
    "right_eye": (["eye.R"], ["eye.R"]),
}


def _side(side: str) -> dict[str, tuple[list[str], list[str]]]:
    s = side
    fingers = [f"finger{i}-{k}.{s}" for i in range(2, 6) for k in (1, 2, 3)]
    toes = [f"toe{i}-{k}.{s}" for i in range(1, 6) for k in ((1, 2) if i == 1 else (1, 2, 3))]  # big toe: 2 bones
    return {
        f"hip.{s}": ([f"upperleg01.{s}", f"upperleg02.{s}"], [f"upperleg01.{s}"]),
        f"knee.{s}": ([f"lowerleg01.{s}", f"lowerleg02.{s}"], [f"lowerleg01.{s}"]),
        f"ankle.{s}": ([f"foot.{s}"], [f"foot.{s}"]),
        f"foot.{s}": (toes, [f"toe{i}-1.{s}" for i in range(1, 6)]),
        f"collar.{s}": ([f"clavicle.{s}", f"shoulder01.{s}"], [f"clavicle.{s}"]),
        f"shoulder.{s}": ([f"upperarm01.{s}", f"upperarm02.{s}"], [f"upperarm01.{s}"]),
        f"elbow.{s}": ([f"lowerarm01.{s}", f"lowerarm02.{s}"], [f"lowerarm01.{s}"]),
        f"wrist.{s}": ([f"wrist.{s}"] + [f"metacarpal{i}.{s}" for i in range(1, 5)] + [f"finger1-{k}.{s}" for k in (1, 2, 3)], [f"wrist.{s}"]),
        f"hand.{s}": (fingers, [f"finger{i}-1.{s}" for i in range(2, 6)]),
    }  # fmt: skip


_L, _R = _side("L"), _side("R")
#: SMPL joint (in SMPL order) → (Anny bones whose weights it takes, bones whose mean head it is).
SMPL_GROUPS = [
    (["root", "pelvis.L", "pelvis.R", "spine05"], ["root"]), _L["hip.L"], _R["hip.R"],
    (["spine04", "spine03"], ["spine04"]), _L["knee.L"], _R["knee.R"], (["spine02"], ["spine02"]),
    _L["ankle.L"], _R["ankle.R"], (["spine01"], ["spine01"]), _L["foot.L"], _R["foot.R"],
    (["neck01", "neck02", "neck03"], ["neck01"]), _L["collar.L"], _R["collar.R"],
    (["head", "eye.L", "eye.R"], ["head"]), _L["shoulder.L"], _R["shoulder.R"],
    _L["elbow.L"], _R["elbow.R"], _L["wrist.L"], _R["wrist.R"], _L["hand.L"], _R["hand.R"],
]  # fmt: skip
#: Anny phenotype ``gender`` of the gendered SMPL files (MakeHuman: 0 female, 1 male).
GENDERS = {"female": 0.0, "male": 1.0, "neutral": 0.5}


def configure_cache() -> None:
    """Points Anny's and Warp's caches into avatarkit's cache unless the user set them.

    Anny's first instantiation builds ~0.8 GB of derived data in about a minute; keeping
    it in one place reuses it across runs, fresh clones and test sessions.

    ``anny.paths`` reads ``ANNY_CACHE_DIR`` once, when ``anny`` is first imported, so
    setting the variable after any import of ``anny`` (a test's ``importorskip``, a
    caller's own import) went unnoticed and Anny cached to ``~/.cache/anny``. The
    folder is therefore also handed to the imported package. Warp reads
    ``WARP_CACHE_PATH`` when Anny first initialises it (its first model), which comes
    after this call.
    """
    os.environ.setdefault("ANNY_CACHE_DIR", str(cache_dir("anny")))
    os.environ.setdefault("WARP_CACHE_PATH", str(cache_dir("warp")))
    try:
        from anny import paths
    except ImportError:
        return
    paths.set_anny_cache_path(os.environ["ANNY_CACHE_DIR"])


def anny_available() -> bool:
    """Whether the optional ``anny`` package is installed (without importing it)."""
    return importlib.util.find_spec("anny") is not None


def import_anny() -> Any:
    """The ``anny`` package, its cache configured (see ``configure_cache``)."""
    if not anny_available():
        raise AvatarkitError("the 'anny' body model needs the optional package: pip install 'avatarkit[anny]'")
    configure_cache()
    import anny

    return anny


@lru_cache(maxsize=2)
def load_anny(kind: str) -> Any:
    """An Anny model: ``head`` (head topology, facial actions) or ``body`` (full body)."""
    anny = import_anny()
    if kind == "head":
        return anny.Anny(rig="makehuman-head", topology="head", facial_actions="all", local_changes="default")
    return anny.Anny(local_changes="default")


def dense_weights(model: Any) -> np.ndarray:
    """Anny's sparse per-vertex bone weights as a dense matrix. [V, bones]"""
    idx = model.vertex_bone_indices.cpu().numpy()
    W = np.zeros((idx.shape[0], model.bone_count))
    np.add.at(W, (np.arange(idx.shape[0])[:, None].repeat(idx.shape[1], 1), idx), model.vertex_bone_weights.cpu().numpy())
    return W


def mesh_parts(model: Any) -> np.ndarray:
    """Connected-component id of every vertex (skin, tongue, eyeballs). [V]"""
    f = model.faces.cpu().numpy()
    V = model.template_vertices.shape[0]
    adjacency = scipy.sparse.coo_matrix((np.ones(f.size), (f.ravel(), np.roll(f, 1, 1).ravel())), shape=(V, V))
    return scipy.sparse.csgraph.connected_components(adjacency, directed=False)[1]


def shape_samples(model: Any, rng: np.random.Generator, gender: float | None) -> tuple[np.ndarray, np.ndarray]:
    """Rest vertices and bone heads of random Anny shapes, in the SMPL/FLAME frame.

    Args:
        model: an Anny model.
        rng: random source.
        gender: fixes the ``gender`` phenotype; None varies it.

    Returns:
        Vertices [N, V, 3] and bone heads [N, bones, 3]; sample 0 is the default person.
    """
    import torch

    labels = list(model.phenotype_labels)
    pheno = rng.uniform(0, 1, size=(SHAPE_SAMPLES, len(labels)))
    local = np.clip(rng.normal(0, LOCAL_CHANGE_STD, size=(SHAPE_SAMPLES, len(model.local_change_labels))), -1, 1)
    pheno[0], local[0] = 0.5, 0.0
    if gender is not None:
        pheno[:, labels.index("gender")] = gender
    verts, heads = [], []
    with torch.no_grad():
        for chunk in np.array_split(np.arange(SHAPE_SAMPLES), SHAPE_SAMPLES // 64):
            out = model(phenotype_kwargs=torch.as_tensor(pheno[chunk]), local_changes_kwargs=torch.as_tensor(local[chunk]))  # cpu: file building runs Anny's model on the CPU
            verts.append(out["rest_vertices"].cpu().numpy() @ FRAME.T)
            heads.append(out["rest_bone_heads"].cpu().numpy() @ FRAME.T)
    return np.concatenate(verts), np.concatenate(heads)


def pca_shapes(samples: np.ndarray, n: int) -> np.ndarray:
    """Principal shape directions around sample 0, one standard deviation each. [V, 3, n]"""
    N, V, _ = samples.shape
    deviation = (samples[1:] - samples[:1]).reshape(N - 1, -1)  # [N-1, V*3]
    _, s, vt = np.linalg.svd(deviation, full_matrices=False)
    keep = min(n, int((s > s[0] * 1e-6).sum()))
    dirs = np.zeros((n, V * 3))
    dirs[:keep] = vt[:keep] * (s[:keep, None] / np.sqrt(N - 1))
    return dirs.reshape(n, V, 3).transpose(1, 2, 0)


def fit_regressor(verts: np.ndarray, targets: np.ndarray, k: int = 48, ridge: float = 1e-4) -> np.ndarray:
    """Per joint, affine weights over its ``k`` nearest vertices that track it over shapes.

    Minimises the joint error over all samples plus ``ridge`` times the distance of the
    weights from uniform, with the weights summing to one (so the regressor commutes with
    translation).

    Args:
        verts: vertices of the shape samples. [S, V, 3]
        targets: joint positions in the same samples. [S, J, 3]
        k: vertices per joint.
        ridge: relative strength of the pull towards uniform weights.

    Returns:
        The regressor. [J, V]
    """
    S, V, _ = verts.shape
    J = targets.shape[1]
    R = np.zeros((J, V))
    for j in range(J):
        ids = np.argsort(np.linalg.norm(verts[0] - targets[0, j], axis=-1))[:k]
        A = (verts[:, ids] - targets[:, j : j + 1]).transpose(0, 2, 1).reshape(S * 3, k)  # [3S, k]
        lam = ridge * np.trace(A.T @ A) / k
        u = np.full(k, 1.0 / k)
        kkt = np.block([[2 * (A.T @ A + lam * np.eye(k)), np.ones((k, 1))], [np.ones((1, k)), np.zeros((1, 1))]])
        rhs = np.concatenate([2 * lam * u, [1.0]])  # targets are zero after centring on the joint
        R[j, ids] = np.linalg.solve(kkt, rhs)[:k]
    return R


def bone_owners(model: Any, groups: list[tuple[list[str], list[str]]], rest_group: int) -> np.ndarray:
    """The joint group of every Anny bone; unlisted bones go to ``rest_group``. [bones]"""
    owner = np.full(model.bone_count, rest_group)
    for j, (bones, _) in enumerate(groups):
        for bone in bones:
            owner[model.bone_labels.index(bone)] = j
    return owner


def group_weights(model: Any, groups: list[tuple[list[str], list[str]]], rest_group: int) -> np.ndarray:
    """Sums Anny's bone weights per joint group; unlisted bones go to ``rest_group``. [V, J]"""
    W = dense_weights(model)
    owner = bone_owners(model, groups, rest_group)
    out = np.zeros((W.shape[0], len(groups)))
    np.add.at(out.T, owner, W.T)
    return out


def group_heads(model: Any, heads: np.ndarray, groups: list[tuple[list[str], list[str]]]) -> np.ndarray:
    """Joint positions as means of the groups' named bone heads. [S, J, 3]"""
    ids = [[model.bone_labels.index(b) for b in named] for _, named in groups]
    return np.stack([heads[:, i].mean(1) for i in ids], 1)


def _jaw_subtree(model: Any) -> list[str]:
    parents = list(model.bone_parents)
    jaw = model.bone_labels.index("jaw")
    inside = [jaw]
    for b in range(jaw + 1, len(parents)):
        if parents[b] in inside:
            inside.append(b)
    return [model.bone_labels[b] for b in inside]


def flame_groups(model: Any) -> list[tuple[list[str], list[str]]]:
    """``FLAME_GROUPS`` with the jaw taking its whole Anny subtree (tongue, teeth, chin)."""
    groups = list(FLAME_GROUPS.values())
    groups[2] = (_jaw_subtree(model), ["jaw"])
    return groups


def flame_weights(model: Any) -> np.ndarray:
    """Skinning weights of the Anny-derived FLAME head over its five joints. [V, 5]

    The FLAME groups' summed bone weights, except that each eyeball turns rigidly with its
    eye joint, as in FLAME (Anny gives eyeball vertices up to 3 % eyelid weight).
    """
    weights = group_weights(model, flame_groups(model), rest_group=1)
    parts = mesh_parts(model)
    for part in np.unique(parts):
        ids = parts == part
        for joint in (3, 4):
            if weights[ids, joint].mean() > 0.5:
                weights[ids] = np.eye(5)[joint]
    return weights


def smpl_weights(model: Any) -> np.ndarray:
    """Skinning weights of the Anny-derived SMPL body over its 24 joints. [V, 24]"""
    return group_weights(model, SMPL_GROUPS, rest_group=15)


def expression_actions(model: Any) -> list[str]:
    """Anny's facial actions in the order of the Anny-derived FLAME expression components.

    Every action but the eye-gaze ones (``eyeLook*``: eyeball rotation is FLAME's eye
    pose), in Anny's order; component ``i`` is the full action ``i``.
    """
    return [a for a in model.facial_action_labels if not a.startswith("eyeLook")]


def head_labels(model: Any, rest: np.ndarray) -> np.ndarray:
    """Region labels of the head topology (as the Anny-derived FLAME file stores them). [V]

    Args:
        model: the Anny head model.
        rest: its rest vertices in the SMPL/FLAME frame (any origin). [V, 3]
    """
    return head_regions(model, rest, flame_weights(model), mesh_parts(model))


def head_regions(model: Any, verts: np.ndarray, weights: np.ndarray, parts: np.ndarray) -> np.ndarray:
    """Region labels of Anny's head topology from its rig and geometry. [V]

    Args:
        model: the Anny head model.
        verts: rest vertices, SMPL/FLAME frame. [V, 3]
        weights: FLAME-group weights (global, neck, jaw, eyes). [V, 5]
        parts: connected-component id per vertex. [V]
    """
    W = dense_weights(model)
    oris = [i for i, b in enumerate(model.bone_labels) if b.startswith("oris")]
    tongue = [i for i, b in enumerate(model.bone_labels) if b.startswith("tongue")]
    eye_mid = verts[weights[:, 3:].sum(1) > 0.5].mean(0)
    d = verts - eye_mid
    skin_part = np.bincount(parts).argmax()
    on_skin = parts == skin_part
    labels = np.full(len(verts), REGIONS["skin"])
    back = (d[:, 1] > -0.03) & (d[:, 2] < -0.075) & ((np.abs(d[:, 0]) < 0.065) | (d[:, 1] > 0.03))  # not the ears
    labels[on_skin & ((d[:, 1] > 0.045) | back)] = REGIONS["hair"]
    brow = (d[:, 1] > 0.016) & (d[:, 1] < 0.03) & (np.abs(d[:, 0]) > 0.01) & (np.abs(d[:, 0]) < 0.05) & (d[:, 2] > -0.004)
    labels[on_skin & brow] = REGIONS["eyebrows"]
    labels[on_skin & (W[:, oris].sum(1) > 0.85)] = REGIONS["lips"]
    labels[on_skin & (verts[:, 1] < verts[:, 1].min() + 0.02)] = REGIONS["clothing"]
    for part in np.unique(parts[~on_skin]):
        ids = parts == part
        if W[ids][:, tongue].sum(1).mean() > 0.5:
            labels[ids] = REGIONS["mouth"]
        elif weights[ids, 3:].sum(1).mean() > 0.5:
            labels[ids] = REGIONS["eyes"]
    return labels


def flame_arrays_from_anny(num_betas: int, num_expression: int, seed: int) -> dict[str, np.ndarray]:
    """All arrays of an Anny-derived FLAME file (see the module docstring)."""
    model = load_anny("head")
    verts, heads = shape_samples(model, np.random.default_rng(seed), None)
    origin = heads[0, model.bone_labels.index("head")]
    verts, heads = verts - origin, heads - origin
    groups = flame_groups(model)
    weights = flame_weights(model)
    joints = group_heads(model, heads, groups)
    actions = [list(model.blendshape_labels).index(f"facial_action:{a}") for a in expression_actions(model)]
    expr = np.zeros((verts.shape[1], 3, num_expression))
    use = actions[:num_expression]
    expr[..., : len(use)] = (model.blendshapes[use].cpu().numpy() @ FRAME.T).transpose(1, 2, 0)
    return {
        "v_template": verts[0],
        "f": model.faces.cpu().numpy(),
        "shapedirs": np.concatenate([pca_shapes(verts, num_betas), expr], -1),
        "posedirs": np.zeros((verts.shape[1], 3, 36)),
        "J_regressor": fit_regressor(verts[:64], joints[:64]),
        "weights": weights,
        "avatarkit_regions": head_regions(model, verts[0], weights, mesh_parts(model)),
    }


def smpl_arrays_from_anny(num_betas: int, gender: str, seed: int) -> dict[str, np.ndarray]:
    """All arrays of an Anny-derived SMPL file (see the module docstring)."""
    if gender not in GENDERS:
        raise AvatarkitError(f"SMPL gender must be one of {sorted(GENDERS)}, got {gender!r}")
    model = load_anny("body")
    fixed = None if gender == "neutral" else GENDERS[gender]
    verts, heads = shape_samples(model, np.random.default_rng(seed), fixed)
    if fixed is not None:  # sample 0 is the template: give it the file's gender
        verts[0], heads[0] = _gendered_rest(model, fixed)
    weights = smpl_weights(model)
    joints = group_heads(model, heads, SMPL_GROUPS)
    return {
        "v_template": verts[0],
        "f": model.faces.cpu().numpy(),
        "shapedirs": pca_shapes(verts, num_betas),
        "posedirs": np.zeros((verts.shape[1], 3, 207)),
        "J_regressor": fit_regressor(verts[:64], joints[:64]),
        "weights": weights,
        "avatarkit_regions": body_regions(model, weights),
    }


def _gendered_rest(model: Any, gender: float) -> tuple[np.ndarray, np.ndarray]:
    import torch

    with torch.no_grad():
        out = model(phenotype_kwargs={"gender": torch.tensor([gender], dtype=torch.float64)})  # cpu: file building runs Anny's model on the CPU
    return out["rest_vertices"][0].cpu().numpy() @ FRAME.T, out["rest_bone_heads"][0].cpu().numpy() @ FRAME.T


def body_regions(model: Any, weights: np.ndarray) -> np.ndarray:
    """Body labels: the head's face labels carried over by shared base-mesh vertex, the
    trunk and thighs (pelvis, hips, spine joints) as clothing, the rest skin. [V]"""
    head = load_anny("head")
    head_verts = head.template_vertices.cpu().numpy() @ FRAME.T
    head_w = group_weights(head, [(g[0] if k != "jaw" else _jaw_subtree(head), g[1]) for k, g in FLAME_GROUPS.items()], 1)
    head_labels = head_regions(head, head_verts, head_w, mesh_parts(head))
    labels = np.where(np.isin(weights.argmax(1), [0, 1, 2, 3, 6, 9]), REGIONS["clothing"], REGIONS["skin"])
    by_base = dict(zip(head.base_mesh_vertex_indices.cpu().numpy().tolist(), head_labels.tolist()))
    carried = [REGIONS[k] for k in ("hair", "eyes", "lips", "eyebrows", "mouth")]
    for i, base in enumerate(model.base_mesh_vertex_indices.cpu().numpy().tolist()):
        if by_base.get(base) in carried:
            labels[i] = by_base[base]
    return labels
