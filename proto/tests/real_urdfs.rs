//! URDF import and export against real robot descriptions as their projects publish them
//! (`tests/data/urdf/`, see its README for where each file comes from and its chain): every
//! chain imports with the URDF's own kinematics, a calibrated model exports into the file and
//! re-imports (with its overlay) to itself, and export changes nothing but `<origin>` elements.
//!
//! The reference kinematics here are the URDFs' own: [`urdf::chain_forward`] composes the
//! `<origin>`s and joint motions directly, independent of the POE model.

use nalgebra::{Rotation3, Unit, Vector3};
use poe_calib_proto::lie::{self, Se3};
use poe_calib_proto::urdf::{self, ExportOptions, UrdfOptions};
use poe_calib_proto::{JointKind, PoeModel};
use quick_xml::events::Event;
use quick_xml::Reader;

const DATA: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../tests/data/urdf/");

fn read(file: &str) -> String {
    std::fs::read_to_string(format!("{DATA}{file}")).unwrap()
}

/// One arm chain of a real URDF: the file, base and tip (tests/data/urdf/README.md), the
/// model's length unit and the movable joints' names.
struct Case {
    file: &'static str,
    base: &'static str,
    tip: &'static str,
    unit: &'static str,
    joints: &'static [&'static str],
}

const CASES: &[Case] = &[
    Case {
        file: "ur5_robot.urdf",
        base: "base_link",
        tip: "tool0",
        unit: "mm",
        joints: &[
            "shoulder_pan_joint",
            "shoulder_lift_joint",
            "elbow_joint",
            "wrist_1_joint",
            "wrist_2_joint",
            "wrist_3_joint",
        ],
    },
    Case {
        file: "panda_erd.urdf",
        base: "panda_link0",
        tip: "panda_link8",
        unit: "m",
        joints: &[
            "panda_joint1",
            "panda_joint2",
            "panda_joint3",
            "panda_joint4",
            "panda_joint5",
            "panda_joint6",
            "panda_joint7",
        ],
    },
    Case {
        file: "panda_arm_hand_drake.urdf",
        base: "panda_link0",
        tip: "panda_link8",
        unit: "mm",
        joints: &[
            "panda_joint1",
            "panda_joint2",
            "panda_joint3",
            "panda_joint4",
            "panda_joint5",
            "panda_joint6",
            "panda_joint7",
        ],
    },
    Case {
        file: "iiwa14_no_collision_drake.urdf",
        base: "iiwa_link_0",
        tip: "iiwa_link_ee",
        unit: "mm",
        joints: &[
            "iiwa_joint_1",
            "iiwa_joint_2",
            "iiwa_joint_3",
            "iiwa_joint_4",
            "iiwa_joint_5",
            "iiwa_joint_6",
            "iiwa_joint_7",
        ],
    },
    // The tip is the last movable joint's child: export adds the tool link.
    Case {
        file: "kuka_iiwa_pybullet.urdf",
        base: "lbr_iiwa_link_0",
        tip: "lbr_iiwa_link_7",
        unit: "cm",
        joints: &[
            "lbr_iiwa_joint_1",
            "lbr_iiwa_joint_2",
            "lbr_iiwa_joint_3",
            "lbr_iiwa_joint_4",
            "lbr_iiwa_joint_5",
            "lbr_iiwa_joint_6",
            "lbr_iiwa_joint_7",
        ],
    },
    // Continuous joints.
    Case {
        file: "kinova_j2s6s200.urdf",
        base: "j2s6s200_link_base",
        tip: "j2s6s200_end_effector",
        unit: "mm",
        joints: &[
            "j2s6s200_joint_1",
            "j2s6s200_joint_2",
            "j2s6s200_joint_3",
            "j2s6s200_joint_4",
            "j2s6s200_joint_5",
            "j2s6s200_joint_6",
        ],
    },
    // Fixed joints inside the chain, old-style transmissions, mimic grippers off the chain.
    Case {
        file: "pr2.urdf",
        base: "torso_lift_link",
        tip: "l_wrist_roll_link",
        unit: "mm",
        joints: &[
            "l_shoulder_pan_joint",
            "l_shoulder_lift_joint",
            "l_upper_arm_roll_joint",
            "l_elbow_flex_joint",
            "l_forearm_roll_joint",
            "l_wrist_flex_joint",
            "l_wrist_roll_joint",
        ],
    },
    // The same arm on the prismatic torso.
    Case {
        file: "pr2.urdf",
        base: "base_link",
        tip: "l_wrist_roll_link",
        unit: "mm",
        joints: &[
            "torso_lift_joint",
            "l_shoulder_pan_joint",
            "l_shoulder_lift_joint",
            "l_upper_arm_roll_joint",
            "l_elbow_flex_joint",
            "l_forearm_roll_joint",
            "l_wrist_flex_joint",
            "l_wrist_roll_joint",
        ],
    },
    // ros2_control.
    Case {
        file: "xarm7.urdf",
        base: "link_base",
        tip: "link_eef",
        unit: "mm",
        joints: &[
            "joint1", "joint2", "joint3", "joint4", "joint5", "joint6", "joint7",
        ],
    },
    // Empty <texture />, top-level <sensor>.
    Case {
        file: "icub.urdf",
        base: "chest",
        tip: "l_hand",
        unit: "mm",
        joints: &[
            "l_shoulder_pitch",
            "l_shoulder_roll",
            "l_shoulder_yaw",
            "l_elbow",
            "l_wrist_prosup",
            "l_wrist_pitch",
            "l_wrist_yaw",
        ],
    },
];

fn scale(unit: &str) -> f64 {
    urdf::unit_scale(unit).unwrap()
}

fn options(base: &str, tip: &str, unit: &str) -> UrdfOptions {
    UrdfOptions {
        base: Some(base.into()),
        tip: Some(tip.into()),
        length_unit: Some(unit.into()),
    }
}

/// `n` configurations spread over the joints' limits (a deterministic low-discrepancy walk).
fn configs(model: &PoeModel, n: usize) -> Vec<Vec<f64>> {
    let mut x = 0.25f64;
    (0..n)
        .map(|_| {
            model
                .joints
                .iter()
                .map(|j| {
                    x = (x + 0.754_877_666_246_692_7).fract();
                    j.limits[0] + x * (j.limits[1] - j.limits[0])
                })
                .collect()
        })
        .collect()
}

/// Translation distance and largest rotation-matrix entry difference.
fn gaps(a: &Se3, b: &Se3) -> (f64, f64) {
    ((a.trans - b.trans).norm(), (a.rot - b.rot).amax())
}

/// A calibrated-looking model: every screw moved by about 1e-3 rad and 1 mm, gains off 1 by up to
/// a few per mille, non-zero joint offsets, the tool moved by a few mm and a degree, and the
/// robot placed away from the instrument's origin (`base`).
fn calibrated(model: &PoeModel) -> PoeModel {
    let s = scale(&model.length_unit);
    let mut m = model.clone();
    for (i, j) in m.joints.iter_mut().enumerate() {
        let f = 1e-3 * (1.0 + 0.3 * i as f64);
        let prismatic = j.kind == JointKind::Prismatic;
        let mut x = j.screw;
        for k in 0..6 {
            // A revolute v is a moment (length unit), a prismatic one a direction.
            let size = if k < 3 || prismatic { 1.0 } else { s };
            x[k] += f * ((k * 7 + i * 3) as f64 + 0.5).sin() * size;
        }
        if prismatic {
            x.fixed_rows_mut::<3>(0).fill(0.0);
            j.offset = 3e-3 * s;
        } else {
            j.offset = 0.01 * (i as f64 - 2.5);
        }
        j.screw = x * (1.0 + f * (i as f64 - 3.0));
        j.project();
    }
    m.home = m.home.compose(&lie::se3_exp(&lie::twist(
        &Vector3::new(0.01, -0.015, 0.005),
        &(Vector3::new(2.0, 1.0, -3.0) * (s * 1e-3)),
    )));
    m.base = lie::se3_exp(&lie::twist(
        &Vector3::new(0.2, -0.4, 2.5),
        &(Vector3::new(2.1, -0.7, 0.4) * s),
    ));
    m.validate().unwrap();
    m
}

/// `text` without its `<origin .../>` (and `<origin ...>...</origin>`) elements.
fn without_origins(text: &str) -> String {
    let mut out = String::new();
    let mut rest = text;
    while let Some(i) = rest.find("<origin") {
        out += &rest[..i];
        let elem = &rest[i..];
        let gt = elem.find('>').unwrap();
        let end = if elem[..gt].ends_with('/') {
            gt + 1
        } else {
            elem.find("</origin>").unwrap() + "</origin>".len()
        };
        rest = &elem[end..];
    }
    out + rest
}

/// The names of the `<link>` children of `<robot>`, read here independently of the importer.
fn links(text: &str) -> Vec<String> {
    let mut r = Reader::from_str(text);
    let mut depth = 0;
    let mut out = Vec::new();
    let name = |e: &quick_xml::events::BytesStart| {
        let a = e.try_get_attribute("name").unwrap().unwrap();
        a.unescape_value().unwrap().into_owned()
    };
    loop {
        match r.read_event().unwrap() {
            Event::Start(e) => {
                if depth == 1 && e.name().as_ref() == b"link" {
                    out.push(name(&e));
                }
                depth += 1;
            }
            Event::Empty(e) if depth == 1 && e.name().as_ref() == b"link" => out.push(name(&e)),
            Event::End(_) => depth -= 1,
            Event::Eof => return out,
            _ => {}
        }
    }
}

#[test]
fn real_arm_chains_import_with_the_urdfs_own_kinematics() {
    for c in CASES {
        let text = read(c.file);
        let (model, chain) = urdf::parse_urdf(&text, c.file, &options(c.base, c.tip, c.unit))
            .unwrap_or_else(|e| panic!("{}: {e}", c.file));
        assert_eq!(chain.movable_names(), c.joints, "{}", c.file);
        let names: Vec<&str> = model
            .joints
            .iter()
            .map(|j| j.name.as_deref().unwrap())
            .collect();
        assert_eq!(names, c.joints, "{}", c.file);
        let s = scale(c.unit);
        for q in configs(&model, 500) {
            let (dt, dr) = gaps(&model.forward(&q), &urdf::chain_forward(&chain, &q));
            assert!(
                dt < 1e-12 * s && dr < 1e-12,
                "{}: {q:?}: {dt:e} {dr:e}",
                c.file
            );
        }
    }
}

#[test]
fn every_chain_of_every_real_urdf_imports_or_is_refused_for_a_reason() {
    let files = [
        "ur5_robot.urdf",
        "panda_erd.urdf",
        "panda_arm_hand_drake.urdf",
        "iiwa14_no_collision_drake.urdf",
        "kuka_iiwa_pybullet.urdf",
        "kinova_j2s6s200.urdf",
        "pr2.urdf",
        "xarm7.urdf",
        "icub.urdf",
    ];
    let mut imported = 0;
    let mut mimics = std::collections::BTreeSet::new();
    for file in files {
        let text = read(file);
        let all = links(&text);
        assert!(all.len() > 5, "{file}");
        for tip in &all {
            // From the URDF's root.
            let opts = UrdfOptions {
                tip: Some(tip.clone()),
                ..Default::default()
            };
            match urdf::parse_urdf(&text, file, &opts) {
                Ok((model, chain)) => {
                    imported += 1;
                    for q in configs(&model, 20) {
                        let (dt, dr) = gaps(&model.forward(&q), &urdf::chain_forward(&chain, &q));
                        assert!(dt < 1e-12 && dr < 1e-12, "{file} -> {tip}");
                    }
                }
                Err(e) => {
                    let e = e.to_string();
                    if let Some((_, rest)) = e.split_once(": mimic: joint \"") {
                        mimics.insert(rest.split('"').next().unwrap().to_string());
                    } else {
                        assert!(
                            e.contains("no movable joint") || e.contains("movable joints between"),
                            "{file} -> {tip}: {e}"
                        );
                    }
                }
            }
        }
    }
    // Chains through the mimic finger of the Panda and the PR2's grippers' mimic joints are
    // refused, naming the first mimic joint on the chain (on the PR2 that is 4 of the 5 a side:
    // the fifth, r_finger_tip, is below r_finger, which is named first).
    assert_eq!(mimics.len(), 9, "{mimics:?}");
    assert!(mimics.contains("panda_finger_joint2"));
    assert!(mimics.contains("l_gripper_r_parallel_root_joint"));
    // Of the 216 links, the others are roots, links fixed to them, or below a mimic joint.
    assert_eq!(imported, 174);
}

#[test]
fn a_calibrated_model_exports_into_real_urdfs_and_reimports_to_itself() {
    for c in CASES {
        let text = read(c.file);
        let (nominal, chain) =
            urdf::parse_urdf(&text, c.file, &options(c.base, c.tip, c.unit)).unwrap();
        let cal = calibrated(&nominal);
        let out = urdf::export_urdf(&text, &chain, &cal, &ExportOptions::default())
            .unwrap_or_else(|e| panic!("{}: {e}", c.file));
        // What the export measured: mm and a degree, well within the bounds.
        let d = out.deviation;
        assert!(
            d.tool_position < d.max_deviation / 3.0 && d.axis_angle < d.max_angle / 3.0,
            "{}: {d:?}",
            c.file
        );
        assert!(out.error_without_overlay > 0.0);
        // The overlay through its file's text, as `import --overlay` reads it.
        let json = serde_json::to_string_pretty(&out.overlay).unwrap();
        let overlay = urdf::parse_overlay(&json, "overlay.json").unwrap();
        assert!(overlay.base.is_some());
        let names: Vec<&str> = overlay.joints.iter().map(|j| j.name.as_str()).collect();
        assert_eq!(names, c.joints);
        assert!(overlay
            .joints
            .iter()
            .all(|j| j.offset != 0.0 && j.gain != 1.0));

        let corrected = format!("corrected-{}", c.file);
        let tool = &out.overlay.tool_link;
        let (mut back, back_chain) =
            urdf::parse_urdf(&out.urdf, &corrected, &options(c.base, tool, c.unit))
                .unwrap_or_else(|e| panic!("{corrected}: {e}"));
        assert_eq!(back_chain.movable_names(), c.joints);
        urdf::apply_overlay(&mut back, &overlay).unwrap();
        let s = scale(c.unit);
        let (dt, dr) = gaps(&back.base, &cal.base);
        assert!(
            dt < 1e-6 * s && dr < 1e-12,
            "{}: base {dt:e} {dr:e}",
            c.file
        );
        let mut worst: (f64, f64) = (0.0, 0.0);
        for q in configs(&cal, 500) {
            let (dt, dr) = gaps(&back.forward(&q), &cal.forward(&q));
            worst = (worst.0.max(dt), worst.1.max(dr));
        }
        // 1e-6 of the unit in position (a nanometre in mm), and the same in rotation.
        assert!(
            worst.0 < 1e-6 && worst.1 < 1e-9,
            "{}: re-imported vs calibrated: {worst:?}",
            c.file
        );
        for (a, b) in back.joints.iter().zip(&cal.joints) {
            assert!((a.offset - b.offset).abs() < 1e-12 * s, "{}", c.file);
            assert_eq!(a.name, b.name);
        }

        // Only <origin> elements changed (and the tool link was appended, if any).
        let mut exported = out.urdf.clone();
        if tool.ends_with("_calibrated") {
            assert_eq!(*tool, format!("{}_calibrated", c.tip));
            let a = exported
                .find("  <!-- poe-calib: the calibrated tool frame -->")
                .unwrap();
            let b = a + exported[a..].find("</robot>").unwrap();
            exported.replace_range(a..b, "");
        } else {
            assert_eq!(tool, c.tip);
        }
        assert_eq!(
            exported.matches("<origin").count(),
            text.matches("<origin").count(),
            "{}",
            c.file
        );
        assert!(
            without_origins(&exported) == without_origins(&text),
            "{}: more than <origin> elements changed",
            c.file
        );
        assert_ne!(exported, text);
    }
}

#[test]
fn two_publications_of_one_robot_accept_each_others_calibrations() {
    // Drake's Panda and franka_ros's describe the same arm: a calibration of one is a
    // calibration of the other (same joint names, same kinematics).
    let drake = read("panda_arm_hand_drake.urdf");
    let erd = read("panda_erd.urdf");
    let opts = options("panda_link0", "panda_link8", "mm");
    let (m, _) = urdf::parse_urdf(&drake, "drake.urdf", &opts).unwrap();
    let (_, chain) = urdf::parse_urdf(&erd, "erd.urdf", &opts).unwrap();
    let out = urdf::export_urdf(&erd, &chain, &calibrated(&m), &ExportOptions::default()).unwrap();
    assert!(out.deviation.tool_position < 10.0, "{:?}", out.deviation);
}

#[test]
fn export_onto_the_wrong_tip_or_robot_is_refused_with_the_size_of_the_mismatch() {
    let ur5 = read("ur5_robot.urdf");
    let (model, _) = urdf::parse_urdf(&ur5, "ur5", &options("base_link", "tool0", "mm")).unwrap();
    let cal = calibrated(&model);
    // One link short of the tool: as many joints, same names, the tool 82.3 mm off, beyond 5 %
    // of the 1.25 m chain.
    let (_, short) =
        urdf::parse_urdf(&ur5, "ur5", &options("base_link", "wrist_3_link", "mm")).unwrap();
    let e = urdf::export_urdf(&ur5, &short, &model, &ExportOptions::default())
        .unwrap_err()
        .to_string();
    assert_eq!(
        e,
        "the model is not a calibration of this URDF's chain (base_link -> wrist_3_link): its tool at zero is 82.3 mm from the URDF's (bound 62.3 mm); wrong --tip or another robot?"
    );
    // ... which stated bounds let through (the tool frames are also 90 degrees apart).
    let wide = ExportOptions {
        max_deviation: Some(100.0),
        max_angle: Some(std::f64::consts::PI),
    };
    urdf::export_urdf(&ur5, &short, &cal, &wide).unwrap();

    // Another robot with as many joints: the Kinova's model onto the UR5, by name ...
    let kinova = read("kinova_j2s6s200.urdf");
    let (k, _) = urdf::parse_urdf(
        &kinova,
        "kinova",
        &options("j2s6s200_link_base", "j2s6s200_end_effector", "mm"),
    )
    .unwrap();
    let (_, ur5_chain) =
        urdf::parse_urdf(&ur5, "ur5", &options("base_link", "tool0", "mm")).unwrap();
    let e = urdf::export_urdf(&ur5, &ur5_chain, &k, &ExportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.starts_with(
            "model joint 1 is \"j2s6s200_joint_1\" but the URDF chain's is \"shoulder_pan_joint\""
        ),
        "{e}"
    );
    // ... and, without names, by its geometry.
    let mut unnamed = k.clone();
    for j in &mut unnamed.joints {
        j.name = None;
    }
    let e = urdf::export_urdf(&ur5, &ur5_chain, &unnamed, &ExportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.starts_with("the model is not a calibration of this URDF's chain (base_link -> tool0): its tool at zero is "),
        "{e}"
    );
    // An axis turned by 20 degrees, the tool where it was.
    let mut tilted = cal.clone();
    let j = &mut tilted.joints[2];
    let (w, v) = (j.w(), j.v());
    let p = w.cross(&v) / w.norm_squared();
    let turn = Rotation3::from_axis_angle(&Unit::new_normalize(w.cross(&Vector3::z())), 0.35);
    let w2 = turn * w;
    j.screw = lie::twist(&w2, &-w2.cross(&p));
    let e = urdf::export_urdf(&ur5, &ur5_chain, &tilted, &ExportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("joint \"elbow_joint\"'s axis is 20.1 deg from the URDF's (bound 10.0 deg)"),
        "{e}"
    );
}

#[test]
fn a_model_with_other_joint_names_is_refused() {
    let ur5 = read("ur5_robot.urdf");
    let (mut model, chain) =
        urdf::parse_urdf(&ur5, "ur5", &options("base_link", "tool0", "mm")).unwrap();
    model.joints[2].name = Some("elbow".into());
    let e = urdf::export_urdf(&ur5, &chain, &model, &ExportOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.starts_with("model joint 3 is \"elbow\" but the URDF chain's is \"elbow_joint\""),
        "{e}"
    );
}

#[test]
fn a_mimic_finger_on_the_chain_is_refused_by_name_and_one_off_it_is_not() {
    let text = read("panda_erd.urdf");
    let err = urdf::parse_urdf(
        &text,
        "panda_erd.urdf",
        &options("panda_link0", "panda_rightfinger", "m"),
    )
    .unwrap_err()
    .to_string();
    assert!(
        err.starts_with("panda_erd.urdf:348: mimic: joint \"panda_finger_joint2\" mimics \"panda_finger_joint1\" (q = 1 * q_panda_finger_joint1 + 0): a coupled joint cannot be calibrated as an independent one"),
        "{err}"
    );
    // The other finger is the mimicked joint, not a mimic: arm plus finger, 8 joints.
    let (m, _) = urdf::parse_urdf(
        &text,
        "panda_erd.urdf",
        &options("panda_link0", "panda_leftfinger", "m"),
    )
    .unwrap();
    assert_eq!(m.dof(), 8);
    assert_eq!(m.joints[7].kind, JointKind::Prismatic);
    // PR2's gripper: a mimic with a multiplier.
    let pr2 = read("pr2.urdf");
    let err = urdf::parse_urdf(
        &pr2,
        "pr2.urdf",
        &options("l_wrist_roll_link", "l_gripper_r_finger_link", "m"),
    )
    .unwrap_err()
    .to_string();
    assert!(err.contains("mimics \"l_gripper_l_finger_joint\""), "{err}");
}

#[test]
fn errors_in_real_files_name_the_line_and_xacro_is_refused() {
    let ur5 = read("ur5_robot.urdf");
    let joint = ur5.find("<joint name=\"elbow_joint\"").unwrap();
    let rpy = joint + ur5[joint..].find("rpy=\"").unwrap();
    let line = ur5[..rpy].matches('\n').count() + 1;
    let mut bad = ur5.clone();
    bad.insert_str(rpy + "rpy=\"".len(), "pi ");
    let e = urdf::parse_urdf(&bad, "ur5_robot.urdf", &options("base_link", "tool0", "m"))
        .unwrap_err()
        .to_string();
    assert!(
        e.starts_with(&format!(
            "ur5_robot.urdf:{line}: joint \"elbow_joint\": origin rpy: \"pi "
        )),
        "{e}"
    );
    let xacro = ur5.replace(
        "<link name=\"world\"/>",
        "<xacro:include filename=\"$(find ur_description)/urdf/ur.transmission.xacro\"/>\n  <link name=\"world\"/>",
    );
    let e = urdf::parse_urdf(&xacro, "ur5_robot.urdf.xacro", &UrdfOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("this is a xacro file (it has <xacro:include> elements)"),
        "{e}"
    );
    assert!(
        e.contains("xacro ur5_robot.urdf.xacro > ur5_robot.urdf"),
        "{e}"
    );
}
