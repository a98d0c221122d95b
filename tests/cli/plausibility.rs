//! A wrong setup or an object that is not a finger is caught with a message naming the cause
//! (issue 9): a wrong shift sign or orientation names the key; a sphere, a flat plate and a
//! 200 mm object are refused as "not a finger" before any unwrap, with the cloud still written.

use crate::common::*;
use std::path::{Path, PathBuf};

fn record(dir: &Path) -> PathBuf {
    record_small(dir, 3)
}

fn replay(set: &Path, spool: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "--config".to_string(),
        small(),
        "replay".into(),
        set.display().to_string(),
        "--out".into(),
        spool.display().to_string(),
    ];
    args.extend(extra.iter().map(|s| s.to_string()));
    let a: Vec<&str> = args.iter().map(String::as_str).collect();
    rollscan(&a)
}

fn edit_manifest(dir: &Path, from: &str, to: &str) {
    let p = dir.join("frameset.toml");
    let text = std::fs::read_to_string(&p).unwrap();
    assert!(text.contains(from), "{from:?} not in the manifest");
    std::fs::write(p, text.replacen(from, to, 1)).unwrap();
}

/// A frame set recorded with shift sign +1 and vertical fringes, replayed with the manifest
/// claiming −1 (or horizontal), decodes as cleanly as before, but its points fall outside the
/// working volume: the replay fails naming the key, writes nothing, and a correct manifest
/// replays fine.
#[test]
fn a_wrong_shift_sign_or_orientation_names_the_key() {
    let t = TempDir::new("wrong-schedule");
    let set = record(t.path());
    let spool = t.path().join("spool");
    let o = replay(&set, &spool, &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    for (tag, from, to, key) in [
        (
            "sign",
            "shift_sign = 1",
            "shift_sign = -1",
            "patterns.shift_sign is likely wrong",
        ),
        (
            "orientation",
            "orientation = \"vertical\"",
            "orientation = \"horizontal\"",
            "patterns.orientation is likely wrong",
        ),
    ] {
        let copy = t.path().join(tag);
        copy_tree(&set, &copy);
        edit_manifest(&copy, from, to);
        let out = t.path().join(format!("spool-{tag}"));
        let o = replay(&copy, &out, &[]);
        let err = stderr(&o);
        assert!(!o.status.success(), "{tag}: replay succeeded:\n{err}");
        assert!(err.contains(key), "{tag}: expected {key:?} in:\n{err}");
        assert!(err.contains("working volume"), "{tag}: {err}");
        assert!(entries(&out).is_empty(), "{tag}: left {:?}", entries(&out));
    }
}

/// `replay --no-unwrap` writes the cloud and the report, no print.
#[test]
fn replay_without_unwrap_writes_the_cloud_only() {
    let t = TempDir::new("no-unwrap");
    let set = record(t.path());
    let spool = t.path().join("spool");
    let o = replay(&set, &spool, &["--no-unwrap"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let e = entries(&spool);
    let dir = spool.join(&e[0]);
    let mut files = entries(&dir);
    files.sort();
    assert_eq!(files, ["cloud.ply", "report.json"]);
    let r: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("report.json")).unwrap()).unwrap();
    assert!(
        r["no_print"]
            .as_str()
            .unwrap()
            .contains("no print asked for"),
        "{r}"
    );
    assert!(r["finger"]["is_finger"].as_bool().unwrap(), "{r}");
    // Every camera's pixels are accounted for: decoded ones reach the cloud or are counted.
    for c in r["cameras"].as_array().unwrap() {
        let n = |k: &str| c[k].as_u64().unwrap();
        let m = &c["merge"];
        let decoded = n("decoded_pixels");
        assert_eq!(
            decoded,
            n("triangulation_failed")
                + n("outside_working_volume")
                + m["offered"].as_u64().unwrap(),
            "{c}"
        );
        assert_eq!(
            m["offered"].as_u64().unwrap(),
            n("points_in_cloud")
                + m["stride"].as_u64().unwrap()
                + m["no_normal_stencil"].as_u64().unwrap()
                + m["seen_better_elsewhere"].as_u64().unwrap(),
            "{c}"
        );
        let d = &c["decode"]["counts"];
        let sum: u64 = [
            "decoded",
            "saturated",
            "unlit",
            "low_modulation",
            "washed_out",
            "inconsistent_order",
            "unconfirmed_order",
            "inconsistent_frames",
            "unreliable_order",
            "projector_edge",
        ]
        .iter()
        .map(|k| d[k].as_u64().unwrap())
        .sum();
        assert_eq!(sum, d["pixels"].as_u64().unwrap(), "{c}");
        assert_eq!(d["decoded"].as_u64().unwrap(), decoded, "{c}");
    }
}

/// A binary PLY of bare points.
fn binary_ply(points: Vec<[f32; 3]>) -> Vec<u8> {
    let c = rollscan::types::PointCloud {
        points,
        ..Default::default()
    };
    rollscan::ply::ply_bytes(&c, rollscan::ply::PlyEncoding::Binary)
}

/// Seeded points on a surface patch `f(u, v)`, u, v uniform in [0, 1).
fn patch(n: usize, f: impl Fn(f64, f64) -> [f64; 3]) -> Vec<[f32; 3]> {
    let mut s = 12345u64;
    let mut u = || {
        s = s
            .wrapping_mul(6_364_136_223_846_793_005)
            .wrapping_add(1_442_695_040_888_963_407);
        (s >> 11) as f64 / (1u64 << 53) as f64
    };
    (0..n)
        .map(|_| {
            let p = f(u(), u());
            [p[0] as f32, p[1] as f32, p[2] as f32]
        })
        .collect()
}

/// A 10 mm sphere's visible cap, a 30 × 40 mm plate and a 200 mm cylinder are each refused as
/// not a finger: exit status 3, a report saying why with no print, and well under a second spent
/// (the finger check's own stage time; no unwrap stage at all).
#[test]
fn objects_that_are_not_fingers_are_refused() {
    use std::f64::consts::PI;
    let t = TempDir::new("not-a-finger");
    let shapes: [(&str, Vec<[f32; 3]>, &str); 3] = [
        (
            "sphere",
            patch(150_000, |u, v| {
                let (th, ph) = (0.45 * PI * u.sqrt(), 2.0 * PI * v);
                let r = 10.0;
                [
                    r * th.sin() * ph.cos(),
                    r * th.sin() * ph.sin(),
                    r * th.cos(),
                ]
            }),
            "not round",
        ),
        (
            "plate",
            patch(150_000, |u, v| {
                [30.0 * u, 40.0 * v, 0.05 * (u * 40.0).sin()]
            }),
            "radius",
        ),
        (
            "long",
            patch(150_000, |u, v| {
                let a = PI * (0.1 + 0.8 * u);
                [8.0 * a.cos(), 200.0 * v, 7.0 * a.sin()]
            }),
            "max_extent_mm",
        ),
    ];
    for (name, points, why) in shapes {
        let ply = t.path().join(format!("{name}.ply"));
        std::fs::write(&ply, binary_ply(points)).unwrap();
        let out = t.path().join(format!("out-{name}"));
        let o = rollscan(&[
            "unwrap",
            ply.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        let err = stderr(&o);
        assert_eq!(o.status.code(), Some(3), "{name}: {err}");
        assert!(err.contains("not a finger"), "{name}: {err}");
        let e = entries(&out);
        assert_eq!(e.len(), 1, "{name}: {e:?}");
        let dir = out.join(&e[0]);
        let mut files = entries(&dir);
        files.sort();
        assert_eq!(files, ["cloud.ply", "report.json"], "{name}");
        let r: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.join("report.json")).unwrap()).unwrap();
        let no_print = r["no_print"].as_str().unwrap();
        assert!(no_print.contains(why), "{name}: {no_print}");
        assert!(r["unwrap"].is_null(), "{name}: {r}");
        let stages = r["stages"].as_array().unwrap();
        assert!(
            stages
                .iter()
                .all(|s| !s["stage"].as_str().unwrap().starts_with("unwrap"))
        );
        let check = stages
            .iter()
            .find(|s| s["stage"] == "finger check")
            .unwrap();
        assert!(
            check["wall_ms"].as_f64().unwrap() < 1000.0,
            "{name}: {check}"
        );
    }
}

/// A replayed scan that fails the finger check (limits set so the simulated finger is too
/// thick) still writes cloud.ply and a report saying why, with exit status 3.
#[test]
fn a_refused_replay_keeps_the_cloud() {
    let t = TempDir::new("refused-replay");
    let set = record(t.path());
    let cfg = t.path().join("strict.toml");
    let base = std::fs::read_to_string(small_rig()).unwrap();
    std::fs::write(&cfg, format!("{base}\n[finger]\nmax_radius_mm = 4.0\n")).unwrap();
    let spool = t.path().join("spool");
    let o = rollscan(&[
        "--config",
        cfg.to_str().unwrap(),
        "replay",
        set.to_str().unwrap(),
        "--out",
        spool.to_str().unwrap(),
    ]);
    assert_eq!(o.status.code(), Some(3), "{}", stderr(&o));
    let dir = spool.join(&entries(&spool)[0]);
    let mut files = entries(&dir);
    files.sort();
    assert_eq!(files, ["cloud.ply", "report.json"]);
    let r: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("report.json")).unwrap()).unwrap();
    assert!(
        r["no_print"]
            .as_str()
            .unwrap()
            .contains("finger.min_radius_mm..max_radius_mm"),
        "{r}"
    );
    assert!(!r["finger"]["is_finger"].as_bool().unwrap());
}
