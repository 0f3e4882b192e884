"""A four-vertex model file in the SMPL layout whose numbers can be followed by hand.

Every vertex is skinned to the root joint, every joint is regressed onto vertex 3
(at (0.5, 0, 0) in the template), and shape coefficient 0 moves vertex 3 along +y,
so the pelvis of shape ``betas`` is ``(0.5, betas[0], 0)``. Pose correctives are zero.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from avatarkit.body_models.files import SMPL_PARENTS, pack, save

TEMPLATE = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0], [0.5, 0.0, 0.0]])


def write_tiny_smpl(path: Path) -> Path:
    V, J = len(TEMPLATE), 24
    shapedirs = np.zeros((V, 3, 2))
    shapedirs[3, 1, 0] = 1.0  # beta 0 lifts the regressed vertex
    regressor = np.zeros((J, V))
    regressor[:, 3] = 1.0
    weights = np.zeros((V, J))
    weights[:, 0] = 1.0
    arrays = {"v_template": TEMPLATE, "f": np.array([[0, 1, 2]]), "shapedirs": shapedirs,
              "posedirs": np.zeros((V, 3, 9 * (J - 1))), "J_regressor": regressor, "weights": weights}  # fmt: skip
    return save(pack(arrays, SMPL_PARENTS, "npz"), Path(path), "npz")
