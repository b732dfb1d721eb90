//! The rotation conversions against scipy's reference values in `tests/data/rotation_reference.json`
//! (made by `tests/data/make_rotation_reference.py`, see its docstring), to 1e-9.

use diffpolicy_robomimic::rotation::*;
use serde_json::Value;

const TOL: f64 = 1e-9;

fn reference() -> Value {
    let path = concat!(
        env!("CARGO_MANIFEST_DIR"),
        "/tests/data/rotation_reference.json"
    );
    serde_json::from_str(&std::fs::read_to_string(path).unwrap()).unwrap()
}

fn vec(v: &Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

fn arr<const N: usize>(v: &Value) -> [f64; N] {
    vec(v).try_into().unwrap()
}

fn mat(v: &Value) -> Matrix3 {
    let rows: Vec<[f64; 3]> = v.as_array().unwrap().iter().map(arr::<3>).collect();
    rows.try_into().unwrap()
}

fn flat(m: &Matrix3) -> Vec<f64> {
    m.iter().flatten().copied().collect()
}

fn assert_close(got: &[f64], want: &[f64], tol: f64, what: &str) {
    assert_eq!(got.len(), want.len(), "{what}");
    let err = got
        .iter()
        .zip(want)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(
        err <= tol,
        "{what}: max |diff| {err:e}\n got  {got:?}\n want {want:?}"
    );
}

#[test]
fn axis_angle_to_matrix_and_rotation_6d_match_scipy() {
    let r = reference();
    let cases = r["cases"].as_array().unwrap();
    assert!(cases.len() > 50);
    for c in cases {
        let v = arr::<3>(&c["axis_angle"]);
        assert_close(
            &flat(&axis_angle_to_matrix(v)),
            &flat(&mat(&c["matrix"])),
            TOL,
            &format!("matrix of {v:?}"),
        );
        assert_close(
            &axis_angle_to_rotation_6d(v),
            &vec(&c["rotation_6d"]),
            TOL,
            &format!("6d of {v:?}"),
        );
    }
}

#[test]
fn back_to_axis_angle_matches_scipy_including_near_zero_and_pi() {
    let r = reference();
    let mut near_pi = 0;
    let mut near_zero = 0;
    for c in r["cases"].as_array().unwrap() {
        let v = arr::<3>(&c["axis_angle"]);
        let d6 = arr::<6>(&c["rotation_6d"]);
        let back = rotation_6d_to_axis_angle(d6);
        let angle = back.iter().map(|x| x * x).sum::<f64>().sqrt();
        if (angle - std::f64::consts::PI).abs() < 1e-2 {
            near_pi += 1;
        }
        if angle < 1e-6 {
            near_zero += 1;
        }
        if c["compare_axis_angle"].as_bool().unwrap() {
            assert_close(
                &back,
                &vec(&c["axis_angle_canonical"]),
                TOL,
                &format!("axis-angle of {v:?}"),
            );
            assert_close(
                &matrix_to_quaternion(mat(&c["matrix"])),
                &vec(&c["quaternion_wxyz"]),
                TOL,
                &format!("quaternion of {v:?}"),
            );
        } else {
            // At exactly pi, v and -v are the same rotation: compare the rotation.
            assert!(
                (angle - std::f64::consts::PI).abs() < TOL,
                "{v:?} -> {back:?}"
            );
        }
        assert_close(
            &flat(&axis_angle_to_matrix(back)),
            &flat(&mat(&c["matrix"])),
            TOL,
            &format!("round trip of {v:?}"),
        );
    }
    assert!(
        near_pi >= 20 && near_zero >= 4,
        "near pi {near_pi}, near zero {near_zero}"
    );
}

#[test]
fn rotation_6d_to_matrix_is_gram_schmidt_on_rows() {
    let r = reference();
    for c in r["gram_schmidt"].as_array().unwrap() {
        let d6 = arr::<6>(&c["rotation_6d"]);
        let m = rotation_6d_to_matrix(d6);
        assert_close(
            &flat(&m),
            &flat(&mat(&c["matrix"])),
            TOL,
            &format!("Gram-Schmidt of {d6:?}"),
        );
        let det = m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
            - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
            + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0]);
        assert!((det - 1.0).abs() < TOL, "det {det}");
        assert_close(
            &rotation_6d_to_axis_angle(d6),
            &vec(&c["axis_angle"]),
            TOL,
            &format!("axis-angle of {d6:?}"),
        );
    }
}

#[test]
fn actions_7_to_10_and_14_to_20_match_and_invert() {
    let r = reference();
    for set in r["actions"].as_array().unwrap() {
        let dim = set["action_dim"].as_u64().unwrap() as usize;
        let rows =
            |key: &str| -> Vec<f64> { set[key].as_array().unwrap().iter().flat_map(vec).collect() };
        let actions = rows("actions");
        let converted = transform_actions(&actions, dim).unwrap();
        assert_eq!(converted.len(), actions.len() / 7 * 10);
        assert_close(
            &converted,
            &rows("actions_10"),
            TOL,
            &format!("{dim}-d actions"),
        );
        let back = undo_transform_actions(&converted, dim / 7 * 10).unwrap();
        assert_close(
            &back,
            &rows("actions_back"),
            TOL,
            &format!("{dim}-d actions back"),
        );
        // One row at a time gives the same.
        let first = transform_action(&actions[..dim]).unwrap();
        assert_eq!(first, converted[..dim / 7 * 10]);
        assert_eq!(undo_transform_action(&first).unwrap(), back[..dim]);
    }
}

/// diffusion_policy's own test of RotationTransformer: 1000 rotation vectors uniform in
/// [-2pi, 2pi]^3 go to 6-D and back to the same rotation (it asserts a distance < 1e-7).
#[test]
fn forward_then_inverse_is_the_same_rotation() {
    let mut state = 0x9E37_79B9_7F4A_7C15u64;
    let mut uniform = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 11) as f64 / (1u64 << 53) as f64
    };
    let two_pi = 2.0 * std::f64::consts::PI;
    for _ in 0..1000 {
        let v = [0, 1, 2].map(|_| (uniform() * 2.0 - 1.0) * two_pi);
        let back = rotation_6d_to_axis_angle(axis_angle_to_rotation_6d(v));
        let (a, b) = (axis_angle_to_matrix(v), axis_angle_to_matrix(back));
        // The angle of a^T b: acos((trace - 1) / 2).
        let trace: f64 = (0..3)
            .map(|i| (0..3).map(|k| a[k][i] * b[k][i]).sum::<f64>())
            .sum();
        let dist = ((trace - 1.0) / 2.0).clamp(-1.0, 1.0).acos();
        assert!(dist < 1e-7, "{v:?} -> {back:?}: {dist}");
        let angle = back.iter().map(|x| x * x).sum::<f64>().sqrt();
        assert!(angle <= std::f64::consts::PI + 1e-12);
    }
}
