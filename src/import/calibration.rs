//! Calibrations from other systems, read from OpenCV FileStorage files into a
//! [`RigCalibration`] (docs/import.md).
//!
//! Two layouts:
//! - **rig**: one map per device, the projector's named `projector`, each with
//!   `camera_matrix`, `distortion_coefficients`, `R` (or a Rodrigues `rvec`), `T` (or `tvec`),
//!   `image_width`, `image_height`: poses world → device in mm, OpenCV's convention, as
//!   `cv::calibrateCamera` + `cv::solvePnP` against a common target give them. The world frame is
//!   kept as it is.
//! - **stereo**: one camera and the projector, the projector's pose relative to the camera
//!   (`X_p = R·X_c + T`), as `cv::stereoCalibrate` writes it (`K1`, `D1`, `K2`, `D2`, `R`, `T`)
//!   or SLStudio (`Kc`, `kc`, `Kp`, `kp`, `Rp`, `Tp`, `frameWidth`, `frameHeight`, `screenResX`,
//!   `screenResY`). The world frame is then placed as rollscan expects (docs/frameset.md): +Z
//!   toward the camera, +Y up in its image, the origin on its optical axis where it passes
//!   closest to the projector's.
//!
//! Every key is known or an error naming the file and key; every number has a bound.

use super::filestorage::{Matrix, Node};
use crate::algo::camera::{Distortion, Pinhole};
use crate::types::{Device, RigCalibration};
use nalgebra::{Matrix3, Rotation3, Vector3};

/// Keys other tools write beside a calibration, read and ignored.
const IGNORED: &[&str] = &[
    "E",
    "F",
    "R1",
    "R2",
    "P1",
    "P2",
    "Q",
    "rms",
    "cam_error",
    "proj_error",
    "stereo_error",
    "reprojection_error",
    "avg_reprojection_error",
    "calibration_time",
    "nr_of_frames",
    "nframes",
    "flags",
];

/// Whether `id` can name a device: 1–64 ASCII letters, digits, `-` and `_`, starting with a
/// letter (OpenCV's own rule for keys, so it round-trips through YAML and XML, and a safe folder
/// name in a frame set).
pub fn valid_device_id(id: &str) -> bool {
    let mut chars = id.chars();
    id.len() <= 64
        && chars.next().is_some_and(|c| c.is_ascii_alphabetic())
        && chars.all(|c| c.is_ascii_alphanumeric() || c == '-' || c == '_')
}

/// Reads a parsed FileStorage tree; `id` names the camera of a stereo layout. Errors name the key.
pub fn rig_from_filestorage(root: &Node, id: &str) -> Result<RigCalibration, String> {
    if !valid_device_id(id) {
        return Err(format!(
            "camera id {id:?}: letters, digits, - and _ only, starting with a letter, at most 64"
        ));
    }
    let Node::Map(top) = root else {
        return Err("the top level is not a map".into());
    };
    if matches!(root.get("projector"), Some(Node::Map(_))) {
        rig_layout(top)
    } else {
        stereo_layout(root, top, id)
    }
}

fn matrix<'a>(n: &'a Node, key: &str, rows: usize, cols: &[usize]) -> Result<&'a Matrix, String> {
    match n {
        Node::Matrix(m) if m.rows == rows && cols.contains(&m.cols) => Ok(m),
        Node::Matrix(m) if m.cols == rows && m.rows == 1 && cols.contains(&1) => Ok(m),
        Node::Matrix(m) => Err(format!(
            "{key}: a {}×{} matrix, expected {rows}×{}",
            m.rows,
            m.cols,
            cols.iter()
                .map(|c| c.to_string())
                .collect::<Vec<_>>()
                .join(" or ")
        )),
        other => Err(format!("{key}: {}, expected a matrix", other.kind())),
    }
}

fn intrinsics(k: &Matrix, key: &str) -> Result<(f64, f64, f64, f64), String> {
    let d = &k.data;
    let (fx, fy, cx, cy) = (d[0], d[4], d[2], d[5]);
    if d[1] != 0.0 || d[3] != 0.0 || d[6] != 0.0 || d[7] != 0.0 || d[8] != 1.0 {
        return Err(format!(
            "{key}: not a camera matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] (skew is not supported)"
        ));
    }
    for (n, v) in [("fx", fx), ("fy", fy)] {
        if !(v > 0.0 && v <= 1e6) {
            return Err(format!("{key}: {n} must be in (0, 1e6] px, not {v}"));
        }
    }
    for (n, v) in [("cx", cx), ("cy", cy)] {
        if v.abs() > 1e6 {
            return Err(format!("{key}: {n} must be within ±1e6 px, not {v}"));
        }
    }
    Ok((fx, fy, cx, cy))
}

/// OpenCV's 4-, 5- or 8-term vector; 12 and 14 only with the thin-prism and tilt terms zero.
fn distortion(n: &Node, key: &str) -> Result<Distortion, String> {
    let m = match n {
        Node::Matrix(m) if m.rows == 1 || m.cols == 1 => m,
        other => return Err(format!("{key}: {}, expected a 1×N matrix", other.kind())),
    };
    let d = &m.data;
    if !matches!(d.len(), 4 | 5 | 8 | 12 | 14) {
        return Err(format!(
            "{key}: {} coefficients; OpenCV writes 4, 5, 8, 12 or 14",
            d.len()
        ));
    }
    if d.len() > 8 && d[8..].iter().any(|&v| v != 0.0) {
        return Err(format!(
            "{key}: the thin-prism or tilt terms (coefficients 9–{}) are not supported",
            d.len()
        ));
    }
    if let Some(v) = d.iter().find(|v| v.abs() > 1e3) {
        return Err(format!("{key}: coefficient {v} is beyond ±1000"));
    }
    let at = |i: usize| d.get(i).copied().unwrap_or(0.0);
    Ok(Distortion {
        k1: at(0),
        k2: at(1),
        p1: at(2),
        p2: at(3),
        k3: at(4),
        k4: at(5),
        k5: at(6),
        k6: at(7),
    })
}

fn rotation(n: &Node, key: &str) -> Result<Matrix3<f64>, String> {
    let m = match n {
        Node::Matrix(m) => m,
        other => return Err(format!("{key}: {}, expected a matrix", other.kind())),
    };
    let r = if m.data.len() == 9 {
        Matrix3::from_row_slice(&m.data)
    } else if m.data.len() == 3 {
        let v = Vector3::new(m.data[0], m.data[1], m.data[2]);
        Rotation3::new(v).into_inner()
    } else {
        return Err(format!(
            "{key}: a {}×{} matrix, expected 3×3 (or a 3-vector Rodrigues rotation)",
            m.rows, m.cols
        ));
    };
    let err = (r * r.transpose() - Matrix3::identity()).abs().max();
    if err > 1e-4 || (r.determinant() - 1.0).abs() > 1e-4 {
        return Err(format!(
            "{key}: not a rotation (R·Rᵀ differs from I by {err:.1e}, det {:.6})",
            r.determinant()
        ));
    }
    Ok(r)
}

fn translation(n: &Node, key: &str) -> Result<Vector3<f64>, String> {
    let m = matrix(n, key, 3, &[1])?;
    let t = Vector3::new(m.data[0], m.data[1], m.data[2]);
    if t.iter().any(|v| v.abs() > 1e5) {
        return Err(format!("{key}: beyond ±1e5 mm"));
    }
    Ok(t)
}

fn size(v: Option<&Node>, key: &str) -> Result<u32, String> {
    match v {
        Some(Node::Int(i)) if (1..=65_536).contains(i) => Ok(*i as u32),
        Some(n) => Err(format!(
            "{key}: must be an integer in [1, 65536], not {n:?}"
        )),
        None => Err(format!("{key}: missing")),
    }
}

fn rig_layout(top: &[(String, Node)]) -> Result<RigCalibration, String> {
    let mut projector = None;
    let mut cameras = Vec::new();
    for (name, node) in top {
        if IGNORED.contains(&name.as_str()) {
            continue;
        }
        let Node::Map(fields) = node else {
            return Err(format!("{name}: {}, expected a device map", node.kind()));
        };
        if !valid_device_id(name) {
            return Err(format!(
                "{name:?}: not a device id (letters, digits, - and _ only, starting with a \
                 letter, at most 64)"
            ));
        }
        let k = |f: &str| format!("{name}.{f}");
        for (f, _) in fields {
            let known = [
                "camera_matrix",
                "distortion_coefficients",
                "R",
                "rvec",
                "T",
                "tvec",
                "image_width",
                "image_height",
            ];
            if !known.contains(&f.as_str()) && !IGNORED.contains(&f.as_str()) {
                return Err(format!("{}: unknown key", k(f)));
            }
        }
        let need = |f: &str| node.get(f).ok_or_else(|| format!("{}: missing", k(f)));
        let km = matrix(need("camera_matrix")?, &k("camera_matrix"), 3, &[3])?;
        let (fx, fy, cx, cy) = intrinsics(km, &k("camera_matrix"))?;
        let dist = distortion(
            need("distortion_coefficients")?,
            &k("distortion_coefficients"),
        )?;
        let (rk, r) = match (node.get("R"), node.get("rvec")) {
            (Some(r), _) => ("R", r),
            (None, Some(r)) => ("rvec", r),
            _ => return Err(format!("{}: missing (or rvec)", k("R"))),
        };
        let rot = rotation(r, &k(rk))?;
        let (tk, t) = match (node.get("T"), node.get("tvec")) {
            (Some(t), _) => ("T", t),
            (None, Some(t)) => ("tvec", t),
            _ => return Err(format!("{}: missing (or tvec)", k("T"))),
        };
        let tr = translation(t, &k(tk))?;
        let model = Pinhole {
            width: size(node.get("image_width"), &k("image_width"))?,
            height: size(node.get("image_height"), &k("image_height"))?,
            fx,
            fy,
            cx,
            cy,
            distortion: dist,
            rotation: rot,
            translation_mm: tr,
        };
        let dev = Device {
            id: name.clone(),
            model,
        };
        if name == "projector" {
            projector = Some(dev);
        } else {
            cameras.push(dev);
        }
    }
    let projector = projector.ok_or("projector: missing")?;
    if cameras.is_empty() {
        return Err("no camera map besides projector".into());
    }
    Ok(RigCalibration { projector, cameras })
}

/// Synonyms of the stereo layout's keys, by role.
const ROLES: &[(&str, &[&str])] = &[
    (
        "camera matrix",
        &["K1", "cameraMatrix1", "M1", "Kc", "cam_K", "camera_matrix"],
    ),
    (
        "camera distortion",
        &[
            "D1",
            "distCoeffs1",
            "kc",
            "cam_kc",
            "distortion_coefficients",
        ],
    ),
    (
        "projector matrix",
        &[
            "K2",
            "cameraMatrix2",
            "M2",
            "Kp",
            "proj_K",
            "projector_matrix",
        ],
    ),
    (
        "projector distortion",
        &["D2", "distCoeffs2", "kp", "proj_kc", "projector_distortion"],
    ),
    ("rotation", &["R", "Rp"]),
    ("translation", &["T", "Tp"]),
    ("camera width", &["image_width", "frameWidth"]),
    ("camera height", &["image_height", "frameHeight"]),
    ("projector width", &["projector_width", "screenResX"]),
    ("projector height", &["projector_height", "screenResY"]),
];

fn stereo_layout(root: &Node, top: &[(String, Node)], id: &str) -> Result<RigCalibration, String> {
    for (k, _) in top {
        let known = ROLES.iter().any(|(_, names)| names.contains(&k.as_str()));
        if !known && !IGNORED.contains(&k.as_str()) {
            return Err(format!(
                "{k}: unknown key (neither a rig layout with a `projector` map nor a stereo \
                 calibration key: docs/import.md lists them)"
            ));
        }
    }
    let find = |role: &str| -> Result<(&str, &Node), String> {
        let names = ROLES
            .iter()
            .find(|(r, _)| *r == role)
            .map(|(_, n)| *n)
            .unwrap_or(&[]);
        let found: Vec<&str> = names
            .iter()
            .copied()
            .filter(|n| root.get(n).is_some())
            .collect();
        match found.as_slice() {
            [one] => Ok((one, root.get(one).unwrap())),
            [] => Err(format!("{}: missing ({role})", names.join(" or "))),
            many => Err(format!("{}: more than one {role} given", many.join(", "))),
        }
    };
    let (kc, kcn) = find("camera matrix")?;
    let (cfx, cfy, ccx, ccy) = intrinsics(matrix(kcn, kc, 3, &[3])?, kc)?;
    let (dc, dcn) = find("camera distortion")?;
    let cam_dist = distortion(dcn, dc)?;
    let (kp, kpn) = find("projector matrix")?;
    let (pfx, pfy, pcx, pcy) = intrinsics(matrix(kpn, kp, 3, &[3])?, kp)?;
    let (dp, dpn) = find("projector distortion")?;
    let proj_dist = distortion(dpn, dp)?;
    let (rk, rn) = find("rotation")?;
    let r_cp = rotation(rn, rk)?;
    let (tk, tn) = find("translation")?;
    let t_cp = translation(tn, tk)?;
    let dim = |role: &str| -> Result<u32, String> {
        let (k, n) = find(role)?;
        size(Some(n), k)
    };
    // World: +Z toward the camera, +Y up in its image (X_c = D·X_w + (0, 0, d)), the origin on
    // the camera's axis at depth d where it passes closest to the projector's axis.
    let flip = Matrix3::from_diagonal(&Vector3::new(1.0, -1.0, -1.0));
    let proj_centre_c = -r_cp.transpose() * t_cp;
    let proj_axis_c = r_cp.transpose() * Vector3::z();
    let d = closest_depth_on_z_axis(&proj_centre_c, &proj_axis_c).ok_or_else(|| {
        format!(
            "{rk}: the projector's optical axis is parallel to the camera's; no working distance"
        )
    })?;
    if !(d > 0.0 && d < 1e5) {
        return Err(format!(
            "{rk}, {tk}: the optical axes converge {d:.1} mm from the camera, not in front of it"
        ));
    }
    let t_c = Vector3::new(0.0, 0.0, d);
    let camera = Device {
        id: id.to_string(),
        model: Pinhole {
            width: dim("camera width")?,
            height: dim("camera height")?,
            fx: cfx,
            fy: cfy,
            cx: ccx,
            cy: ccy,
            distortion: cam_dist,
            rotation: flip,
            translation_mm: t_c,
        },
    };
    let projector = Device {
        id: "projector".into(),
        model: Pinhole {
            width: dim("projector width")?,
            height: dim("projector height")?,
            fx: pfx,
            fy: pfy,
            cx: pcx,
            cy: pcy,
            distortion: proj_dist,
            rotation: r_cp * flip,
            translation_mm: r_cp * t_c + t_cp,
        },
    };
    Ok(RigCalibration {
        projector,
        cameras: vec![camera],
    })
}

/// Depth z of the point on the line x = y = 0 (the camera's axis) closest to the line `p + s·u`.
fn closest_depth_on_z_axis(p: &Vector3<f64>, u: &Vector3<f64>) -> Option<f64> {
    let z = Vector3::z();
    let (a, b, c) = (z.dot(&z), z.dot(u), u.dot(u));
    let den = a * c - b * b;
    if den.abs() < 1e-9 {
        return None;
    }
    let w = -p;
    let (d, e) = (z.dot(&w), u.dot(&w));
    Some((b * e - c * d) / den)
}

/// The rig as a FileStorage tree in the rig layout (for exports and round trips).
pub fn rig_to_filestorage(cal: &RigCalibration) -> Node {
    let dev = |d: &Device| {
        let m = &d.model;
        let mat = |rows, cols, data: Vec<f64>| {
            Node::Matrix(Matrix {
                rows,
                cols,
                dt: "d".into(),
                data,
            })
        };
        let dd = m.distortion;
        let mut dist = vec![dd.k1, dd.k2, dd.p1, dd.p2, dd.k3];
        if dd.k4 != 0.0 || dd.k5 != 0.0 || dd.k6 != 0.0 {
            dist.extend([dd.k4, dd.k5, dd.k6]);
        }
        let r = &m.rotation;
        Node::Map(vec![
            (
                "camera_matrix".into(),
                mat(3, 3, vec![m.fx, 0.0, m.cx, 0.0, m.fy, m.cy, 0.0, 0.0, 1.0]),
            ),
            ("distortion_coefficients".into(), mat(1, dist.len(), dist)),
            (
                "R".into(),
                mat(3, 3, (0..9).map(|i| r[(i / 3, i % 3)]).collect()),
            ),
            (
                "T".into(),
                mat(3, 1, m.translation_mm.iter().copied().collect()),
            ),
            ("image_width".into(), Node::Int(m.width as i64)),
            ("image_height".into(), Node::Int(m.height as i64)),
        ])
    };
    let mut top = vec![("projector".to_string(), dev(&cal.projector))];
    for c in &cal.cameras {
        top.push((c.id.clone(), dev(c)));
    }
    Node::Map(top)
}
