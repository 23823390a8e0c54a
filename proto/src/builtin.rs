//! Built-in robot models: the paper's Puma 560 (Fig. 3), its 3R elbow (Fig. 1) and a SCARA with a
//! prismatic joint, each as a nominal and an "actual" (as-built) model.
//!
//! The Puma's actual row for joint 3 is printed `v3 = (0.01, 0.00206185, -106)` and breaks
//! `w3 . v3 = 0`; the one-digit correction `v3x = 0.1` restores it (see docs/METHOD.md).
//! Every solved-for digit of the table (`v1z = -0.002 / 0.96`, ...) is computed here exactly, so that
//! each actual screw satisfies its constraint to rounding.

use crate::lie::{self, Se3};
use crate::model::{Joint, PoeModel};
use nalgebra::Vector3;

/// Names accepted by [`builtin`], with a one-line description each.
pub const BUILTINS: &[(&str, &str)] = &[
    (
        "puma560-nominal",
        "Puma 560-type 6R arm, nominal screws (paper Fig. 3)",
    ),
    (
        "puma560-actual",
        "Puma 560-type 6R arm, as built (paper Fig. 3, v3x corrected to 0.1)",
    ),
    (
        "elbow3r-nominal",
        "3R elbow arm of paper Fig. 1 (L1 = 400 mm, L2 = 300 mm)",
    ),
    (
        "elbow3r-actual",
        "3R elbow arm with tilted axes, gain and length errors",
    ),
    (
        "scara-nominal",
        "RRPR SCARA with a prismatic third joint (travel 0..200 mm)",
    ),
    (
        "scara-actual",
        "RRPR SCARA with tilted axes, a prismatic gain error and tool offset",
    ),
];

/// Looks up a built-in model by name.
pub fn builtin(name: &str) -> Option<PoeModel> {
    let m = match name {
        "puma560-nominal" => puma560_nominal(),
        "puma560-actual" => puma560_actual(),
        "elbow3r-nominal" => elbow3r_nominal(),
        "elbow3r-actual" => elbow3r_actual(),
        "scara-nominal" => scara_nominal(),
        "scara-actual" => scara_actual(),
        _ => return None,
    };
    Some(m)
}

fn screw_home(gamma_w: [f64; 3], gamma_v: [f64; 3]) -> Se3 {
    lie::se3_exp(&lie::twist(
        &Vector3::from(gamma_w),
        &Vector3::from(gamma_v),
    ))
}

fn build(name: &str, joints: Vec<Joint>, home: Se3) -> PoeModel {
    PoeModel::new(name, "mm", joints, home).expect("built-in models are valid")
}

/// The paper's nominal Puma 560 (Fig. 3).
pub fn puma560_nominal() -> PoeModel {
    let r = Joint::revolute_screw;
    build(
        "puma560-nominal",
        vec![
            r([0.0, 0.0, 1.0], [0.0, 0.0, 0.0]),
            r([0.0, -1.0, 0.0], [0.0, 0.0, 0.0]),
            r([0.0, -1.0, 0.0], [0.0, 0.0, -100.0]),
            r([0.0, 0.0, -1.0], [-50.0, 250.0, 0.0]),
            r([0.0, -1.0, 0.0], [-20.0, 0.0, -250.0]),
            r([0.0, 0.0, -1.0], [-50.0, 250.0, 0.0]),
        ],
        screw_home([0.0, 0.0, 0.0], [250.0, 50.0, -20.0]),
    )
}

/// The paper's actual Puma 560 (Fig. 3), with the `v3x = 0.1` correction.
pub fn puma560_actual() -> PoeModel {
    let r = Joint::revolute_screw;
    build(
        "puma560-actual",
        vec![
            r([0.05, 0.0, 0.96], [0.04, -0.03, -0.002 / 0.96]),
            r([-0.04, -1.08, 0.01], [-0.03, 0.0017 / 1.08, 0.05]),
            r([0.02, -0.97, 0.0], [0.1, 0.002 / 0.97, -106.0]),
            r([0.005, 0.001, -0.99], [-51.0, 248.0, -0.007 / 0.99]),
            r([-0.02, -1.04, 0.308 / 250.0], [-20.6, 0.1, -250.0]),
            r([-0.01, -0.002, -1.0], [-51.0, 250.0, 0.01]),
        ],
        screw_home([0.0015, 0.01, 0.891 / 20.6], [254.0, 51.0, -20.6]),
    )
}

const L1: f64 = 400.0;
const L2: f64 = 300.0;

/// The 3R elbow of paper Fig. 1: `w1 = z`, `w2 = w3 = -y`, joint 3 at `(L1, 0, 0)`, tool at
/// `(L1 + L2, 0, 0)`.
pub fn elbow3r_nominal() -> PoeModel {
    build(
        "elbow3r-nominal",
        vec![
            Joint::revolute(Vector3::z(), Vector3::zeros()),
            Joint::revolute(-Vector3::y(), Vector3::zeros()),
            Joint::revolute(-Vector3::y(), Vector3::new(L1, 0.0, 0.0)),
        ],
        Se3::new(
            nalgebra::Matrix3::identity(),
            Vector3::new(L1 + L2, 0.0, 0.0),
        ),
    )
}

/// The elbow as built: axes tilted by a few mrad, gains off by up to 2 %, link 1 2 mm long.
pub fn elbow3r_actual() -> PoeModel {
    build(
        "elbow3r-actual",
        vec![
            Joint::revolute(
                Vector3::new(0.004, -0.002, 1.01),
                Vector3::new(0.5, -0.3, 0.0),
            ),
            Joint::revolute(
                Vector3::new(0.003, -0.98, 0.006),
                Vector3::new(0.0, 0.0, 1.2),
            ),
            Joint::revolute(
                Vector3::new(-0.005, -1.02, 0.002),
                Vector3::new(L1 + 2.0, 0.4, -0.8),
            ),
        ],
        screw_home([0.002, -0.004, 0.003], [L1 + L2 + 1.5, -0.7, 0.9]),
    )
}

/// An RRPR SCARA: two parallel vertical revolute axes, a vertical prismatic quill travelling
/// 0..200 mm downwards, and a wrist roll.
pub fn scara_nominal() -> PoeModel {
    let mut j4 = Joint::revolute(Vector3::z(), Vector3::new(650.0, 0.0, 0.0));
    j4.limits = [-std::f64::consts::PI, std::f64::consts::PI];
    build(
        "scara-nominal",
        vec![
            Joint::revolute(Vector3::z(), Vector3::zeros()),
            Joint::revolute(Vector3::z(), Vector3::new(350.0, 0.0, 0.0)),
            Joint::prismatic([0.0, 0.0, -1.0], [0.0, 200.0]),
            j4,
        ],
        Se3::new(
            nalgebra::Matrix3::identity(),
            Vector3::new(650.0, 0.0, 150.0),
        ),
    )
}

/// The SCARA as built: tilted axes, a 1.5 % quill gain error and a tool offset.
pub fn scara_actual() -> PoeModel {
    build(
        "scara-actual",
        vec![
            Joint::revolute(
                Vector3::new(0.002, -0.001, 1.0),
                Vector3::new(0.3, 0.2, 0.0),
            ),
            Joint::revolute(
                Vector3::new(-0.003, 0.002, 0.995),
                Vector3::new(351.2, -0.6, 0.0),
            ),
            Joint::prismatic([0.004, -0.002, -1.015], [0.0, 200.0]),
            Joint::revolute(
                Vector3::new(0.001, 0.004, 1.003),
                Vector3::new(649.1, 0.8, 0.0),
            ),
        ],
        screw_home([0.003, -0.002, 0.01], [650.6, 1.1, 148.8]),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_builtin_is_valid_and_named_consistently() {
        for (name, _) in BUILTINS {
            let m = builtin(name).unwrap();
            assert_eq!(&m.name, name);
            m.validate().unwrap();
        }
        assert!(builtin("nope").is_none());
    }

    #[test]
    fn puma_actual_satisfies_every_constraint_to_rounding() {
        let m = puma560_actual();
        for j in &m.joints {
            assert!(j.w().dot(&j.v()).abs() < 1e-15, "{j:?}");
        }
        let g = m.home_twist();
        assert!(lie::angular(&g).dot(&lie::linear(&g)).abs() < 1e-12);
    }

    #[test]
    fn puma_uncalibrated_zero_pose_distance_is_the_papers_7_27() {
        let d = puma560_nominal().zero_pose_distance(&puma560_actual());
        assert!((d - 7.27).abs() < 0.005, "d = {d}");
    }

    #[test]
    fn elbow_forward_kinematics_matches_geometry() {
        // q = (0, 0, pi/2): the forearm points straight up (w3 = -y rotates x towards +z).
        let m = elbow3r_nominal();
        let tf = m.forward(&[0.0, 0.0, std::f64::consts::FRAC_PI_2]);
        assert!(
            (tf.trans - Vector3::new(L1, 0.0, L2)).norm() < 1e-12,
            "{}",
            tf.trans
        );
        // q1 = pi/2 swings the whole arm to +y.
        let tf = m.forward(&[std::f64::consts::FRAC_PI_2, 0.0, 0.0]);
        assert!((tf.trans - Vector3::new(0.0, L1 + L2, 0.0)).norm() < 1e-12);
    }

    #[test]
    fn scara_quill_moves_down_by_its_travel() {
        let m = scara_nominal();
        let tf = m.forward(&[0.0, 0.0, 120.0, 0.0]);
        assert!((tf.trans - Vector3::new(650.0, 0.0, 30.0)).norm() < 1e-12);
    }
}
