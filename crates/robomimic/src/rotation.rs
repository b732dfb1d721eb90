//! Rotation conversions of diffusion_policy's absolute actions: its
//! `RotationTransformer('axis_angle', 'rotation_6d')`
//! (`diffusion_policy/model/common/rotation_transformer.py`), which goes through the rotation
//! matrix with pytorch3d's functions (`pytorch3d/transforms/rotation_conversions.py`), written
//! here in `f64` with the same conventions and the same names.
//!
//! Conventions (pytorch3d's): a rotation matrix `R` acts on column vectors, `x' = R x`;
//! quaternions are `[w, x, y, z]`, real part first; an axis-angle vector `v = θ n` turns by
//! `θ = |v|` radians anticlockwise about the unit axis `n`.
//!
//! - `axis_angle → matrix` (`axis_angle_to_matrix`, its default path through the quaternion):
//!   `q = [cos(θ/2), n sin(θ/2)]`, computed as `v · sin(θ/2)/θ` (`0.5·sinc(θ/2π)` in pytorch3d,
//!   `1/2` at `θ = 0`), then `quaternion_to_matrix`:
//!   `R = I + s·[[-(y²+z²), xy-zw, xz+yw], [xy+zw, -(x²+z²), yz-xw], [xz-yw, yz+xw, -(x²+y²)]]`
//!   with `s = 2/|q|²`.
//! - `matrix → rotation_6d` (`matrix_to_rotation_6d`): the first two **rows** of `R`,
//!   `R[..., :2, :].reshape(6)` (Zhou et al. 2019, "On the Continuity of Rotation
//!   Representations in Neural Networks", arXiv:1812.07035).
//! - `rotation_6d → matrix` (`rotation_6d_to_matrix`, Gram–Schmidt, section B of Zhou et al.):
//!   `b1 = a1/|a1|`, `b2 = normalize(a2 - (b1·a2) b1)`, `b3 = b1 × b2`, and `R` has rows
//!   `b1, b2, b3` (`normalize` divides by `max(|x|, 1e-12)`, as `torch.nn.functional.normalize`).
//! - `matrix → axis_angle` (`matrix_to_axis_angle`, default path): `matrix_to_quaternion` takes
//!   the best-conditioned of four candidates (the largest of `√(1±R00±R11±R22)`) and makes
//!   `w ≥ 0` (`standardize_quaternion`); then `quaternion_to_axis_angle`:
//!   `θ/2 = atan2(|xyz|, w)` and `v = xyz / (sin(θ/2)/θ)`, so `θ ∈ [0, π]`.
//!
//! The absolute actions of diffusion_policy (`dataset/robomimic_replay_lowdim_dataset.py`,
//! `_data_to_obs`, and `env_runner/robomimic_lowdim_runner.py`, `undo_transform_action`): each
//! arm's 7 numbers `[pos 3, axis-angle 3, gripper 1]` become 10 `[pos 3, rotation_6d 6,
//! gripper 1]`; two arms (14 numbers, the first arm's 7 then the second's) become 20.

/// A 3×3 matrix, `m[row][col]`.
pub type Matrix3 = [[f64; 3]; 3];

/// `sin(x/2)/x`, i.e. pytorch3d's `0.5 * sinc(x / (2π))`, `1/2` at 0.
fn half_sinc(angle: f64) -> f64 {
    if angle == 0.0 {
        0.5
    } else {
        (0.5 * angle).sin() / angle
    }
}

fn norm3(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

/// `torch.nn.functional.normalize` (eps 1e-12).
fn normalize3(v: [f64; 3]) -> [f64; 3] {
    let n = norm3(v).max(1e-12);
    [v[0] / n, v[1] / n, v[2] / n]
}

fn dot3(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

fn cross3(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// pytorch3d `axis_angle_to_quaternion`: `[w, x, y, z]`.
pub fn axis_angle_to_quaternion(axis_angle: [f64; 3]) -> [f64; 4] {
    let angle = norm3(axis_angle);
    let s = half_sinc(angle);
    [
        (0.5 * angle).cos(),
        axis_angle[0] * s,
        axis_angle[1] * s,
        axis_angle[2] * s,
    ]
}

/// pytorch3d `quaternion_to_matrix` (`[w, x, y, z]`, need not be unit).
pub fn quaternion_to_matrix(q: [f64; 4]) -> Matrix3 {
    let [r, i, j, k] = q;
    let two_s = 2.0 / (r * r + i * i + j * j + k * k);
    [
        [
            1.0 - two_s * (j * j + k * k),
            two_s * (i * j - k * r),
            two_s * (i * k + j * r),
        ],
        [
            two_s * (i * j + k * r),
            1.0 - two_s * (i * i + k * k),
            two_s * (j * k - i * r),
        ],
        [
            two_s * (i * k - j * r),
            two_s * (j * k + i * r),
            1.0 - two_s * (i * i + j * j),
        ],
    ]
}

/// pytorch3d `axis_angle_to_matrix` (through the quaternion, its default).
pub fn axis_angle_to_matrix(axis_angle: [f64; 3]) -> Matrix3 {
    quaternion_to_matrix(axis_angle_to_quaternion(axis_angle))
}

/// pytorch3d `_sqrt_positive_part`: `sqrt(max(0, x))`.
fn sqrt_positive_part(x: f64) -> f64 {
    if x > 0.0 {
        x.sqrt()
    } else {
        0.0
    }
}

/// pytorch3d `standardize_quaternion`: the real part made non-negative.
pub fn standardize_quaternion(q: [f64; 4]) -> [f64; 4] {
    if q[0] < 0.0 {
        [-q[0], -q[1], -q[2], -q[3]]
    } else {
        q
    }
}

/// pytorch3d `matrix_to_quaternion`: `[w, x, y, z]` with `w ≥ 0`.
pub fn matrix_to_quaternion(m: Matrix3) -> [f64; 4] {
    let [[m00, m01, m02], [m10, m11, m12], [m20, m21, m22]] = m;
    let q_abs = [
        sqrt_positive_part(1.0 + m00 + m11 + m22),
        sqrt_positive_part(1.0 + m00 - m11 - m22),
        sqrt_positive_part(1.0 - m00 + m11 - m22),
        sqrt_positive_part(1.0 - m00 - m11 + m22),
    ];
    // The quaternion multiplied by each of r, i, j, k.
    let quat_by_rijk = [
        [q_abs[0] * q_abs[0], m21 - m12, m02 - m20, m10 - m01],
        [m21 - m12, q_abs[1] * q_abs[1], m10 + m01, m02 + m20],
        [m02 - m20, m10 + m01, q_abs[2] * q_abs[2], m12 + m21],
        [m10 - m01, m20 + m02, m21 + m12, q_abs[3] * q_abs[3]],
    ];
    // The best-conditioned candidate: the first largest q_abs, as torch.argmax.
    let mut best = 0;
    for (idx, &v) in q_abs.iter().enumerate().skip(1) {
        if v > q_abs[best] {
            best = idx;
        }
    }
    let denom = 2.0 * q_abs[best].max(0.1);
    let c = quat_by_rijk[best];
    standardize_quaternion([c[0] / denom, c[1] / denom, c[2] / denom, c[3] / denom])
}

/// pytorch3d `quaternion_to_axis_angle`.
pub fn quaternion_to_axis_angle(q: [f64; 4]) -> [f64; 3] {
    let norm = norm3([q[1], q[2], q[3]]);
    let half_angle = norm.atan2(q[0]);
    // 0.5 * sinc(half_angle / π) = sin(half_angle) / (2 half_angle).
    let s = if half_angle == 0.0 {
        0.5
    } else {
        half_angle.sin() / (2.0 * half_angle)
    };
    [q[1] / s, q[2] / s, q[3] / s]
}

/// pytorch3d `matrix_to_axis_angle` (through the quaternion, its default): angle in `[0, π]`.
pub fn matrix_to_axis_angle(m: Matrix3) -> [f64; 3] {
    quaternion_to_axis_angle(matrix_to_quaternion(m))
}

/// pytorch3d `matrix_to_rotation_6d`: the first two rows, `m[:2, :].reshape(6)`.
pub fn matrix_to_rotation_6d(m: Matrix3) -> [f64; 6] {
    [m[0][0], m[0][1], m[0][2], m[1][0], m[1][1], m[1][2]]
}

/// pytorch3d `rotation_6d_to_matrix`: Gram–Schmidt on the two 3-vectors, rows `b1, b2, b1 × b2`.
pub fn rotation_6d_to_matrix(d6: [f64; 6]) -> Matrix3 {
    let a1 = [d6[0], d6[1], d6[2]];
    let a2 = [d6[3], d6[4], d6[5]];
    let b1 = normalize3(a1);
    let d = dot3(b1, a2);
    let b2 = normalize3([a2[0] - d * b1[0], a2[1] - d * b1[1], a2[2] - d * b1[2]]);
    let b3 = cross3(b1, b2);
    [b1, b2, b3]
}

/// `RotationTransformer('axis_angle', 'rotation_6d').forward`.
pub fn axis_angle_to_rotation_6d(axis_angle: [f64; 3]) -> [f64; 6] {
    matrix_to_rotation_6d(axis_angle_to_matrix(axis_angle))
}

/// `RotationTransformer('axis_angle', 'rotation_6d').inverse`.
pub fn rotation_6d_to_axis_angle(d6: [f64; 6]) -> [f64; 3] {
    matrix_to_axis_angle(rotation_6d_to_matrix(d6))
}

/// An action row whose length is not one the conversion takes.
#[derive(Debug, thiserror::Error, PartialEq, Eq)]
#[error("{what}: got {len} numbers, expected {expected}")]
pub struct ActionDimError {
    pub what: &'static str,
    pub len: usize,
    pub expected: &'static str,
}

/// One arm, `[pos 3, axis-angle 3, gripper 1]` → `[pos 3, rotation_6d 6, gripper 1]`.
fn arm_7_to_10(a: &[f64], out: &mut Vec<f64>) {
    if let [x, y, z, rx, ry, rz, g] = *a {
        out.extend_from_slice(&[x, y, z]);
        out.extend_from_slice(&axis_angle_to_rotation_6d([rx, ry, rz]));
        out.push(g);
    }
}

/// One arm, `[pos 3, rotation_6d 6, gripper 1]` → `[pos 3, axis-angle 3, gripper 1]`.
fn arm_10_to_7(a: &[f64], out: &mut Vec<f64>) {
    if let [x, y, z, r0, r1, r2, r3, r4, r5, g] = *a {
        out.extend_from_slice(&[x, y, z]);
        out.extend_from_slice(&rotation_6d_to_axis_angle([r0, r1, r2, r3, r4, r5]));
        out.push(g);
    }
}

/// diffusion_policy's absolute-action conversion (`_data_to_obs` with `abs_action`), for a batch
/// of rows.
///
/// # Shapes
/// `actions`: `(T, action_dim)` flat, `action_dim` 7 (one arm) or 14 (two arms, 2 × 7);
/// returns `(T, 10)` or `(T, 20)` flat.
pub fn transform_actions(actions: &[f64], action_dim: usize) -> Result<Vec<f64>, ActionDimError> {
    convert(
        actions,
        action_dim,
        7,
        "axis-angle action",
        "7 or 14 per row",
        arm_7_to_10,
    )
}

/// diffusion_policy's `undo_transform_action` (the robomimic runner), for a batch of rows: the
/// 6-D rotation back to axis-angle, for the controller's absolute input.
///
/// # Shapes
/// `actions`: `(T, action_dim)` flat, `action_dim` 10 (one arm) or 20 (two arms, 2 × 10);
/// returns `(T, 7)` or `(T, 14)` flat.
pub fn undo_transform_actions(
    actions: &[f64],
    action_dim: usize,
) -> Result<Vec<f64>, ActionDimError> {
    convert(
        actions,
        action_dim,
        10,
        "rotation_6d action",
        "10 or 20 per row",
        arm_10_to_7,
    )
}

/// One row: 7 → 10 or 14 → 20.
pub fn transform_action(action: &[f64]) -> Result<Vec<f64>, ActionDimError> {
    transform_actions(action, action.len())
}

/// One row: 10 → 7 or 20 → 14.
pub fn undo_transform_action(action: &[f64]) -> Result<Vec<f64>, ActionDimError> {
    undo_transform_actions(action, action.len())
}

fn convert(
    actions: &[f64],
    action_dim: usize,
    arm_dim: usize,
    what: &'static str,
    expected: &'static str,
    arm: fn(&[f64], &mut Vec<f64>),
) -> Result<Vec<f64>, ActionDimError> {
    if action_dim != arm_dim && action_dim != 2 * arm_dim {
        return Err(ActionDimError {
            what,
            len: action_dim,
            expected,
        });
    }
    if !actions.len().is_multiple_of(action_dim) {
        return Err(ActionDimError {
            what: "action batch (not a whole number of rows)",
            len: actions.len(),
            expected,
        });
    }
    let out_arm = if arm_dim == 7 { 10 } else { 7 };
    let mut out = Vec::with_capacity(actions.len() / arm_dim * out_arm);
    for row in actions.chunks_exact(arm_dim) {
        arm(row, &mut out);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn identity_and_zero() {
        let m = axis_angle_to_matrix([0.0; 3]);
        assert_eq!(m, [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]);
        assert_eq!(matrix_to_axis_angle(m), [0.0; 3]);
        assert_eq!(
            axis_angle_to_rotation_6d([0.0; 3]),
            [1.0, 0.0, 0.0, 0.0, 1.0, 0.0]
        );
    }

    #[test]
    fn wrong_dims_are_errors() {
        assert!(transform_actions(&[0.0; 8], 8).is_err());
        assert!(transform_actions(&[0.0; 15], 7).is_err());
        assert!(undo_transform_action(&[0.0; 7]).is_err());
        assert_eq!(transform_actions(&[], 7), Ok(vec![]));
    }
}
