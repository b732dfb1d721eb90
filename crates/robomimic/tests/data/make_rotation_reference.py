"""Writes rotation_reference.json, the reference values of tests/rotation.rs.

Made once with scipy 1.17 / numpy 2.4 in a scratch venv (scipy is not in the project's venvs):
    python3 -m venv /tmp/h5venv && /tmp/h5venv/bin/pip install h5py scipy numpy
    /tmp/h5venv/bin/python crates/robomimic/tests/data/make_rotation_reference.py \
        crates/robomimic/tests/data/rotation_reference.json

The values come from scipy.spatial.transform.Rotation (an implementation independent of
pytorch3d's, with the same conventions: matrices act on column vectors, rotation vectors have
their angle in [0, pi]) and, for the Gram-Schmidt of non-orthonormal 6-D inputs, from numpy's
QR decomposition (Householder) with its signs fixed so that R's diagonal is positive.
diffusion_policy's rotation_6d is the first two ROWS of the matrix (pytorch3d's
matrix_to_rotation_6d, `matrix[..., :2, :]`).
"""
import json
import sys

import numpy as np
from scipy.spatial.transform import Rotation

rng = np.random.default_rng(20240522)
PI = np.pi


def unit(v):
    v = np.asarray(v, dtype=np.float64)
    return v / np.linalg.norm(v)


rotvecs = [np.zeros(3), np.array([1e-12, 0, 0]), np.array([0, -1e-8, 0]), np.array([3e-7, 2e-7, -1e-7])]
for axis in ([1, 0, 0], [0, 1, 0], [0, 0, 1], [1, 1, 1], [-1, 2, 0.5]):
    for angle in (PI - 1e-3, PI - 1e-6, PI + 1e-6, PI + 1e-3, PI, 2 * PI - 1e-3, 0.5, -2.0):
        rotvecs.append(angle * unit(axis))
for _ in range(3):
    axis = unit(rng.normal(size=3))
    for angle in (PI - 1e-7, PI, PI + 1e-7):
        rotvecs.append(angle * axis)
# As diffusion_policy's own test of RotationTransformer: uniform in [-2 pi, 2 pi]^3.
rotvecs.extend(rng.uniform(-2 * PI, 2 * PI, size=(40, 3)))

cases = []
for v in rotvecs:
    r = Rotation.from_rotvec(v)
    m = r.as_matrix()
    angle = r.magnitude()
    cases.append({
        "axis_angle": v.tolist(),
        "matrix": m.tolist(),
        "rotation_6d": m[:2, :].reshape(6).tolist(),
        "axis_angle_canonical": Rotation.from_matrix(m).as_rotvec().tolist(),
        # At an angle of exactly pi, v and -v are the same rotation: only the matrix is compared.
        "compare_axis_angle": bool(abs(angle - PI) > 1e-9),
        "quaternion_wxyz": np.roll(r.as_quat(canonical=True), 1).tolist(),
    })

gram_schmidt = []
for _ in range(20):
    d6 = rng.normal(size=6) * rng.uniform(0.1, 3.0)
    a = np.stack([d6[:3], d6[3:]], axis=1)  # columns a1, a2
    q, rr = np.linalg.qr(a)
    q = q * np.sign(np.diag(rr))  # positive diagonal: q[:, 0] = a1/|a1|, q[:, 1] along a2's residual
    b1, b2 = q[:, 0], q[:, 1]
    m = np.stack([b1, b2, np.cross(b1, b2)], axis=0)  # rows
    gram_schmidt.append({
        "rotation_6d": d6.tolist(),
        "matrix": m.tolist(),
        "det": float(np.linalg.det(m)),
        "axis_angle": Rotation.from_matrix(m).as_rotvec().tolist(),
    })

actions = []
for arms in (1, 2):
    a = rng.uniform(-1, 1, size=(3, arms, 7))
    a[..., 3:6] = rng.uniform(-PI, PI, size=(3, arms, 3))
    rows10 = []
    for row in a:
        arm_rows = []
        for arm in row:
            m = Rotation.from_rotvec(arm[3:6]).as_matrix()
            arm_rows.append(np.concatenate([arm[:3], m[:2, :].reshape(6), arm[6:]]))
        rows10.append(np.concatenate(arm_rows))
    back = a.copy()
    for row in back:
        for arm in row:
            arm[3:6] = Rotation.from_rotvec(arm[3:6]).as_rotvec()  # canonical, angle in [0, pi]
    actions.append({
        "action_dim": 7 * arms,
        "actions": a.reshape(3, 7 * arms).tolist(),
        "actions_10": np.stack(rows10).tolist(),
        "actions_back": back.reshape(3, 7 * arms).tolist(),
    })

out = {
    "_comment": "Made by make_rotation_reference.py beside this file (scipy " + __import__("scipy").__version__
    + ", numpy " + np.__version__ + "); see its docstring.",
    "cases": cases,
    "gram_schmidt": gram_schmidt,
    "actions": actions,
}
with open(sys.argv[1], "w") as f:
    json.dump(out, f, indent=None, separators=(",", ":"))
    f.write("\n")
print(len(cases), "cases,", len(gram_schmidt), "gram-schmidt,", len(actions), "action sets")
