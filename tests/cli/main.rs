//! The built binary end to end on the small simulated rig: scan folders, record/replay, and bad
//! input (each case must fail with a message naming the file and field, and leave no scan folder).

#[path = "../common/mod.rs"]
mod common;
// The other command-line suites, in this one binary (one link instead of four in CI).
mod batch;
mod formats;
mod import;
mod plausibility;
mod simd;
use common::*;
use std::path::{Path, PathBuf};

/// Records seed 7 on the small rig into `dir/set`.
fn record(dir: &Path) -> PathBuf {
    record_small(dir, 7)
}

/// One scan on the small rig into `spool`.
fn scan_small(spool: &Path) {
    let o = rollscan(&[
        "--config",
        &small(),
        "scan",
        "--out",
        spool.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
}

fn only_scan_folder(spool: &Path) -> PathBuf {
    let e = entries(spool);
    assert_eq!(e.len(), 1, "{e:?}");
    spool.join(&e[0])
}

#[test]
fn scan_writes_a_complete_private_scan_folder() {
    let t = TempDir::new("scan");
    let spool = t.path().join("spool");
    scan_small(&spool);
    let dir = only_scan_folder(&spool);
    let mut files = entries(&dir);
    files.sort();
    assert_eq!(
        files,
        [
            "cloud.ply",
            "mask.png",
            "print.png",
            "report.json",
            "stretch.png"
        ]
    );
    let print =
        rollscan::output::read_gray_png(&std::fs::read(dir.join("print.png")).unwrap()).unwrap();
    assert_eq!(
        print.pixels_per_metre,
        Some(19_685),
        "print.png must say 500 ppi"
    );
    // The foreground (issue 10): one region, no holes; inside it no white pixel, outside plain
    // white.
    let mask =
        rollscan::output::read_gray_png(&std::fs::read(dir.join("mask.png")).unwrap()).unwrap();
    assert_eq!((mask.width, mask.height), (print.width, print.height));
    let (w, h) = (mask.width as usize, mask.height as usize);
    let fg: Vec<bool> = mask.samples8.iter().map(|&v| v == 255).collect();
    let inside = fg.iter().filter(|&&f| f).count();
    assert!(inside > w * h / 4, "foreground {inside} of {}", w * h);
    for (i, (&f, &g)) in fg.iter().zip(&print.samples8).enumerate() {
        assert!(f == (g != 255), "pixel {i}: mask {f}, print {g}");
    }
    let reach = |want: bool, seeds: Vec<usize>| {
        let mut seen = vec![false; w * h];
        let mut stack = seeds;
        for &s in &stack {
            seen[s] = true;
        }
        while let Some(i) = stack.pop() {
            let (r, c) = (i / w, i % w);
            for j in [
                (c > 0).then(|| i - 1),
                (c + 1 < w).then(|| i + 1),
                (r > 0).then(|| i - w),
                (r + 1 < h).then(|| i + w),
            ]
            .into_iter()
            .flatten()
            {
                if fg[j] == want && !seen[j] {
                    seen[j] = true;
                    stack.push(j);
                }
            }
        }
        seen.iter().filter(|&&s| s).count()
    };
    let first = fg.iter().position(|&f| f).unwrap();
    assert_eq!(
        reach(true, vec![first]),
        inside,
        "the foreground is not one region"
    );
    let border: Vec<usize> = (0..w * h)
        .filter(|&i| !fg[i] && (i < w || i >= w * (h - 1) || i % w == 0 || i % w == w - 1))
        .collect();
    assert_eq!(
        reach(false, border),
        w * h - inside,
        "the foreground has holes"
    );
    use std::os::unix::fs::PermissionsExt;
    let mode = std::fs::metadata(dir.join("cloud.ply"))
        .unwrap()
        .permissions()
        .mode()
        & 0o777;
    assert_eq!(mode & 0o007, 0, "cloud.ply is readable by others: {mode:o}");
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("report.json")).unwrap()).unwrap();
    let points = report["cloud"]["points"].as_u64().unwrap();
    assert!(points > 10_000, "{report}");
    assert_eq!(
        report["decode"]["all"]["fringe_order_errors"], 0,
        "{report}"
    );
    assert!(
        report["stages"]
            .as_array()
            .unwrap()
            .iter()
            .any(|s| s["stage"] == "merge")
    );
    // The cameras decode at once: the `decode` entry is the group's wall, and every camera's
    // own entries (each at most the group) come after it, before the working-volume check.
    let stages: Vec<(&str, f64)> = report["stages"]
        .as_array()
        .unwrap()
        .iter()
        .map(|s| (s["stage"].as_str().unwrap(), s["wall_ms"].as_f64().unwrap()))
        .collect();
    let group = stages.iter().position(|s| s.0 == "decode").unwrap();
    let volume = stages.iter().position(|s| s.0 == "working volume").unwrap();
    let own = &stages[group + 1..volume];
    assert_eq!(own.len(), 6, "{stages:?}");
    for (name, ms) in own {
        assert!(name.starts_with("decode:") || name.starts_with("triangulate:"));
        assert!(*ms <= stages[group].1, "{stages:?}");
    }
    let ply = std::fs::read(dir.join("cloud.ply")).unwrap();
    let head = String::from_utf8_lossy(&ply[..400]);
    assert!(
        head.starts_with("ply\nformat binary_little_endian 1.0\n"),
        "{head}"
    );
    assert!(
        head.contains(&format!("element vertex {points}\n")),
        "{head}"
    );
}

/// simulate → replay gives the cloud a direct scan of the same seed gives, bit for bit.
#[test]
fn replay_of_a_recording_reproduces_the_direct_scan_exactly() {
    let t = TempDir::new("replay");
    let set = record(t.path());
    for f in [
        "frameset.toml",
        "cam-left/000.png",
        "cam-right/011.png",
        "truth/print.png",
        "truth/minutiae.json",
        "truth/grid.json",
        "truth/cam-centre_hit.npy",
    ] {
        assert!(set.join(f).is_file(), "{f} missing");
    }
    let (direct, replayed) = (t.path().join("direct"), t.path().join("replayed"));
    let o = rollscan(&[
        "--config",
        &small(),
        "scan",
        "--seed",
        "7",
        "--out",
        direct.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = rollscan(&[
        "--config",
        &small(),
        "replay",
        set.to_str().unwrap(),
        "--out",
        replayed.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let a = std::fs::read(only_scan_folder(&direct).join("cloud.ply")).unwrap();
    let b = std::fs::read(only_scan_folder(&replayed).join("cloud.ply")).unwrap();
    assert!(a == b, "clouds differ ({} vs {} bytes)", a.len(), b.len());
    // The replayed report has the decode metrics too (truth travels with the frame set).
    let r: serde_json::Value = serde_json::from_slice(
        &std::fs::read(only_scan_folder(&replayed).join("report.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(r["source"]["kind"], "replay");
    assert!(
        r["decode"]["all"]["decoded_fraction"].as_f64().unwrap() > 0.9,
        "{r}"
    );
    // The unwrap truth travels too: the replay reports the live scan's distortion exactly, and a
    // print correlation (against the recorded truth print) close to the live one (against φ).
    let live: serde_json::Value = serde_json::from_slice(
        &std::fs::read(only_scan_folder(&direct).join("report.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(r["unwrap"]["distortion"], live["unwrap"]["distortion"]);
    assert_eq!(
        r["unwrap"]["minutiae_pairs"],
        live["unwrap"]["minutiae_pairs"]
    );
    let (a, b) = (
        r["unwrap"]["print_ncc"].as_f64().unwrap(),
        live["unwrap"]["print_ncc"].as_f64().unwrap(),
    );
    assert!((a - b).abs() < 0.03, "replayed NCC {a}, live {b}");
    assert!(
        r["unwrap"]["print_ncc_mirrored"].as_f64().unwrap() < 0.3,
        "{r}"
    );
}

/// Edits the manifest of a copy of `set` with `edit`, replays it, and checks the failure.
fn replay_fails(set: &Path, tag: &str, edit: impl FnOnce(&Path), expect: &[&str]) {
    let t = TempDir::new(tag);
    let copy = t.path().join("set");
    copy_tree(set, &copy);
    edit(&copy);
    let spool = t.path().join("spool");
    let (o, peak_kib) = rollscan_measured(&[
        "--config",
        &small(),
        "replay",
        copy.to_str().unwrap(),
        "--out",
        spool.to_str().unwrap(),
    ]);
    let err = stderr(&o);
    assert!(!o.status.success(), "{tag}: replay succeeded");
    // A refused set is refused before its frames are decoded: far less memory than the set's
    // 36 frames (a failure after decoding some frames stays well under it too, on this rig).
    assert!(peak_kib < 100 * 1024, "{tag}: peak RSS {peak_kib} KiB");
    assert_eq!(o.status.code(), Some(1), "{tag}: {:?}\n{err}", o.status);
    for e in expect {
        assert!(err.contains(e), "{tag}: expected {e:?} in:\n{err}");
    }
    assert!(
        entries(&spool).is_empty(),
        "{tag}: left {:?}",
        entries(&spool)
    );
}

/// A PNG with a valid header claiming `w` × `h` 8-bit grey pixels and a few bytes of data.
fn huge_png_header(w: u32, h: u32) -> Vec<u8> {
    fn chunk(out: &mut Vec<u8>, kind: &[u8; 4], data: &[u8]) {
        out.extend((data.len() as u32).to_be_bytes());
        let start = out.len();
        out.extend(kind);
        out.extend(data);
        // CRC-32 (ISO-HDLC) over type and data.
        let mut crc = 0xffff_ffffu32;
        for &b in &out[start..] {
            crc ^= b as u32;
            for _ in 0..8 {
                crc = if crc & 1 != 0 {
                    (crc >> 1) ^ 0xedb8_8320
                } else {
                    crc >> 1
                };
            }
        }
        out.extend((!crc).to_be_bytes());
    }
    let mut out = b"\x89PNG\r\n\x1a\n".to_vec();
    let mut ihdr = Vec::new();
    ihdr.extend(w.to_be_bytes());
    ihdr.extend(h.to_be_bytes());
    ihdr.extend([8, 0, 0, 0, 0]);
    chunk(&mut out, b"IHDR", &ihdr);
    // A stored (uncompressed) zlib block of 16 zero bytes: a valid start of the image data.
    let mut idat = vec![0x78, 0x01, 0x01, 16, 0, !16u8, 0xff];
    idat.extend([0u8; 16]);
    chunk(&mut out, b"IDAT", &idat);
    chunk(&mut out, b"IEND", &[]);
    out
}

fn edit_manifest(dir: &Path, f: impl FnOnce(String) -> String) {
    let p = dir.join("frameset.toml");
    let text = std::fs::read_to_string(&p).unwrap();
    let new = f(text.clone());
    assert_ne!(new, text, "the edit changed nothing");
    std::fs::write(p, new).unwrap();
}

/// Removes the `k`-th `[[frames]]` table.
fn drop_frame_entry(text: String, k: usize) -> String {
    let starts: Vec<usize> = text.match_indices("[[frames]]").map(|(i, _)| i).collect();
    let end = starts.get(k + 1).copied().unwrap_or_else(|| {
        text[starts[k]..]
            .find("\n[")
            .map_or(text.len(), |e| starts[k] + e + 1)
    });
    format!("{}{}", &text[..starts[k]], &text[end..])
}

#[test]
fn bad_frame_sets_fail_clearly_and_write_nothing() {
    let t = TempDir::new("bad");
    let set = record(t.path());
    let manifest = "frameset.toml";
    replay_fails(
        &set,
        "missing-file",
        |d| std::fs::remove_file(d.join("cam-left/003.png")).unwrap(),
        &["cam-left/003.png", "cannot open"],
    );
    replay_fails(
        &set,
        "missing-entry",
        |d| edit_manifest(d, |t| drop_frame_entry(t, 3)),
        &[manifest, "missing frame", "pattern 3"],
    );
    replay_fails(
        &set,
        "extra-frame",
        |d| edit_manifest(d, |t| t.replacen("pattern = 11", "pattern = 12", 1)),
        &[manifest, "frames[11].pattern", "extra frame"],
    );
    replay_fails(
        &set,
        "doubled-frame",
        |d| edit_manifest(d, |t| t.replacen("pattern = 1\n", "pattern = 0\n", 1)),
        &[manifest, "appears twice"],
    );
    replay_fails(
        &set,
        "wrong-size",
        |d| {
            std::fs::write(
                d.join("cam-centre/000.png"),
                rollscan::output::png_gray8(10, 10, &[0; 100], None),
            )
            .unwrap()
        },
        &["cam-centre/000.png", "10×10", "320×256"],
    );
    // A 84-byte PNG whose header claims 100000 × 100000 pixels: refused from its header, before
    // any pixel is decoded (it took 29 s and 9.5 GB before).
    replay_fails(
        &set,
        "huge-header",
        |d| {
            std::fs::write(
                d.join("cam-left/003.png"),
                huge_png_header(100_000, 100_000),
            )
            .unwrap()
        },
        &["cam-left/003.png", "100000×100000", "320×256"],
    );
    // A manifest claiming 10⁹ phase steps: refused by its bound before anything is allocated
    // (21.9 GB and the kernel's OOM killer before).
    replay_fails(
        &set,
        "steps",
        |d| edit_manifest(d, |t| t.replacen("steps = 4", "steps = 1000000000", 1)),
        &[manifest, "steps", "[3, 64]"],
    );
    replay_fails(
        &set,
        "wrong-depth",
        |d| {
            std::fs::write(
                d.join("cam-centre/004.png"),
                rollscan::output::png_gray16(320, 256, &vec![0; 320 * 256]),
            )
            .unwrap()
        },
        &["cam-centre/004.png", "16-bit", "bit_depth = 8"],
    );
    replay_fails(
        &set,
        "corrupt-png",
        |d| {
            let p = d.join("cam-right/007.png");
            let b = std::fs::read(&p).unwrap();
            std::fs::write(&p, &b[..b.len() / 2]).unwrap();
        },
        &["cam-right/007.png", "PNG"],
    );
    replay_fails(
        &set,
        "outside",
        |d| {
            edit_manifest(d, |t| {
                t.replacen(
                    "file = \"cam-left/000.png\"",
                    "file = \"../../escape.png\"",
                    1,
                )
            })
        },
        &[manifest, "frames.file", "outside the frame set folder"],
    );
    replay_fails(
        &set,
        "absolute",
        |d| {
            edit_manifest(d, |t| {
                t.replacen("file = \"cam-left/000.png\"", "file = \"/etc/passwd\"", 1)
            })
        },
        &[manifest, "outside the frame set folder"],
    );
    replay_fails(
        &set,
        "version",
        |d| edit_manifest(d, |t| t.replacen("version = 1", "version = 2", 1)),
        &[manifest, "unknown manifest version 2"],
    );
    replay_fails(
        &set,
        "singular",
        |d| {
            edit_manifest(d, |t| {
                let i = t.find("[projector]").unwrap();
                let j = i + t[i..].find("rotation = [[").unwrap() + "rotation = [[".len();
                let k = j + t[j..].find(']').unwrap();
                format!("{}0.0, 0.0, 0.0{}", &t[..j], &t[k..])
            })
        },
        &[manifest, "projector", "rotation", "not invertible"],
    );
    replay_fails(
        &set,
        "no-manifest",
        |d| std::fs::remove_file(d.join(manifest)).unwrap(),
        &[manifest, "cannot read"],
    );
}

#[test]
fn bad_config_names_the_file_and_key() {
    let t = TempDir::new("cfg");
    let cfg = t.path().join("bad.toml");
    let spool = t.path().join("spool");
    std::fs::write(
        &cfg,
        "[decode]\nmin_modulation = 0.04\nmax_order_residual = 1.0\n",
    )
    .unwrap();
    let o = rollscan(&[
        "--config",
        cfg.to_str().unwrap(),
        "scan",
        "--out",
        spool.to_str().unwrap(),
    ]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(
        e.contains("bad.toml") && e.contains("max_order_residual"),
        "{e}"
    );
    std::fs::write(&cfg, "[sim.finger]\nhalf_width_mm = -3.0\n").unwrap();
    let o = rollscan(&[
        "--config",
        cfg.to_str().unwrap(),
        "scan",
        "--out",
        spool.to_str().unwrap(),
    ]);
    let e = stderr(&o);
    assert!(
        !o.status.success() && e.contains("bad.toml") && e.contains("sim.finger.half_width_mm"),
        "{e}"
    );
    assert!(entries(&spool).is_empty());
}

/// A binary PLY of bare points.
fn binary_ply(points: Vec<[f32; 3]>) -> Vec<u8> {
    let c = rollscan::types::PointCloud {
        points,
        ..Default::default()
    };
    rollscan::ply::ply_bytes(&c, rollscan::ply::PlyEncoding::Binary)
}

/// `rollscan unwrap` takes any PLY cloud (here a scan's own, in ASCII), and refuses bad ones
/// with a message naming the file, writing nothing.
#[test]
fn unwrap_command_takes_a_ply_and_refuses_bad_clouds() {
    let t = TempDir::new("unwrap");
    let spool = t.path().join("spool");
    scan_small(&spool);
    let ply = only_scan_folder(&spool).join("cloud.ply");
    let cloud = rollscan::ply::read_ply(&std::fs::read(&ply).unwrap()).unwrap();
    let ascii = t.path().join("cloud-ascii.ply");
    std::fs::write(
        &ascii,
        rollscan::ply::ply_bytes(&cloud, rollscan::ply::PlyEncoding::Ascii),
    )
    .unwrap();
    let out = t.path().join("out");
    let methods = [
        "surface",
        "hull",
        "cylinder",
        "equidistant",
        "sphere",
        "springs",
    ];
    for method in methods {
        let o = rollscan(&[
            "unwrap",
            ascii.to_str().unwrap(),
            "--method",
            method,
            "--out",
            out.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{method}: {}", stderr(&o));
    }
    assert_eq!(entries(&out).len(), methods.len());
    let mut seen = Vec::new();
    for d in entries(&out) {
        let r: serde_json::Value =
            serde_json::from_slice(&std::fs::read(out.join(&d).join("report.json")).unwrap())
                .unwrap();
        seen.push(r["unwrap"]["method"].as_str().unwrap().to_string());
        match r["unwrap"]["method"].as_str().unwrap() {
            "springs" => assert!(r["unwrap"]["springs"]["iterations"].as_u64().unwrap() > 0),
            "sphere" => assert!(r["unwrap"]["sphere"]["radius_mm"].as_f64().unwrap() > 5.0),
            _ => {}
        }
        assert!(out.join(&d).join("print.png").is_file());
        assert!(
            r["unwrap"]["print"]["width_px"].as_u64().unwrap() > 100,
            "{r}"
        );
    }
    seen.sort();
    let mut want: Vec<String> = methods.iter().map(|m| m.to_string()).collect();
    want.sort();
    assert_eq!(seen, want);
    // The texture and fused signals need the light a file's cloud does not have: refused by
    // name, nothing written.
    let fused = t.path().join("fused.toml");
    std::fs::write(&fused, "[unwrap]\nridge_signal = \"fused\"\n").unwrap();
    let refused = t.path().join("refused");
    let o = rollscan(&[
        "--config",
        fused.to_str().unwrap(),
        "unwrap",
        ascii.to_str().unwrap(),
        "--out",
        refused.to_str().unwrap(),
    ]);
    let e = stderr(&o);
    assert!(!o.status.success(), "fused on a .ply succeeded");
    assert!(
        e.contains("cloud-ascii.ply") && e.contains("ridge_signal") && e.contains("no light"),
        "{e}"
    );
    assert!(entries(&refused).is_empty(), "{:?}", entries(&refused));
    let bad = t.path().join("bad.ply");
    let failed = t.path().join("failed");
    let cases: Vec<(&str, Vec<u8>, &str)> = vec![
        (
            "empty",
            rollscan::ply::ply_bytes(&Default::default(), rollscan::ply::PlyEncoding::Binary),
            "empty",
        ),
        (
            "nan",
            {
                let mut c = cloud.clone();
                c.points[100][2] = f32::NAN;
                rollscan::ply::ply_bytes(&c, rollscan::ply::PlyEncoding::Binary)
            },
            "non-finite",
        ),
        (
            "few",
            {
                let c = rollscan::types::PointCloud {
                    points: cloud.points[..4].to_vec(),
                    ..Default::default()
                };
                rollscan::ply::ply_bytes(&c, rollscan::ply::PlyEncoding::Binary)
            },
            "at least",
        ),
        (
            "plane",
            {
                let pts = (0..5000)
                    .map(|i| [(i % 70) as f32 * 0.1, (i / 70) as f32 * 0.1, 1.0])
                    .collect();
                binary_ply(pts)
            },
            "plane",
        ),
        (
            "line",
            {
                let pts = (0..5000)
                    .map(|i| [i as f32 * 0.1, 0.5 * i as f32, 1.0])
                    .collect();
                binary_ply(pts)
            },
            "line",
        ),
        (
            "truncated",
            {
                let b = std::fs::read(&ply).unwrap();
                b[..b.len() - 1000].to_vec()
            },
            "truncated",
        ),
        (
            "malformed",
            b"ply\nformat ascii 1.0\nelement vertex two\nend_header\n".to_vec(),
            "bad element count",
        ),
        // A 1 m cube and coordinates ×1e30: clouds no finger's size, refused by the finger check
        // in milliseconds (28.8 s and 5.4 GB, and "too small for its base grid", before).
        (
            "cube",
            {
                let pts = (0..5000u32)
                    .map(|i| {
                        let h =
                            |k: u32| (i.wrapping_mul(2_654_435_761).rotate_left(k) % 1000) as f32;
                        [h(0), h(11), h(22)]
                    })
                    .collect();
                binary_ply(pts)
            },
            "",
        ),
        (
            "scaled",
            {
                let pts = (0..5000)
                    .map(|i| {
                        let a = i as f32 * 0.01;
                        [8e30 * a.cos(), i as f32 * 1e28, 8e30 * a.sin()]
                    })
                    .collect();
                binary_ply(pts)
            },
            "",
        ),
        // Counts are checked against the limit and the file's size before any allocation (a
        // claimed 4·10⁹ vertices aborted on a 48 GB allocation before, 2⁶⁴ − 1 panicked).
        (
            "huge-count",
            b"ply\nformat binary_little_endian 1.0\nelement vertex 4000000000\nproperty float x\n\
              property float y\nproperty float z\nend_header\n"
                .to_vec(),
            "more than the limit",
        ),
        (
            "max-count",
            b"ply\nformat ascii 1.0\nelement vertex 18446744073709551615\nproperty float x\n\
              property float y\nproperty float z\nend_header\n1 2 3\n"
                .to_vec(),
            "more than the limit",
        ),
        (
            "count-vs-size",
            b"ply\nformat binary_little_endian 1.0\nelement vertex 10000000\nproperty float x\n\
              property float y\nproperty float z\nend_header\n0123456789ab"
                .to_vec(),
            "truncated",
        ),
    ];
    for (tag, bytes, expect) in cases {
        std::fs::write(&bad, bytes).unwrap();
        let (o, peak_kib) = rollscan_measured(&[
            "unwrap",
            bad.to_str().unwrap(),
            "--out",
            failed.to_str().unwrap(),
        ]);
        let e = stderr(&o);
        assert!(peak_kib < 100 * 1024, "{tag}: peak RSS {peak_kib} KiB");
        if ["empty", "few", "plane", "line", "cube", "scaled"].contains(&tag) {
            // Clouds that parse but are no finger are refused by the finger check before any
            // unwrap: exit status 3, the file named, a report saying why (issue 9).
            assert_eq!(o.status.code(), Some(3), "{tag}: {e}");
            assert!(
                e.contains("bad.ply") && e.contains("not a finger"),
                "{tag}: {e}"
            );
            let dirs = entries(&failed);
            assert_eq!(dirs.len(), 1, "{tag}");
            let mut files = entries(&failed.join(&dirs[0]));
            files.sort();
            assert_eq!(files, ["cloud.ply", "report.json"], "{tag}");
            std::fs::remove_dir_all(&failed).unwrap();
            continue;
        }
        assert!(!o.status.success(), "{tag}: succeeded");
        assert!(
            e.contains("bad.ply") && e.contains(expect),
            "{tag}: expected {expect:?} in:\n{e}"
        );
        assert!(
            entries(&failed).is_empty(),
            "{tag}: left {:?}",
            entries(&failed)
        );
    }
}

/// `scan --count 3` runs three captures through the two-stage pipeline: three complete scan
/// folders, each a different capture (fresh sensor noise), all measured against truth.
/// Work derived from the cloud and the config (base cells ∝ area / cell², landmarks × flattened
/// vertices, here every base vertex (`coarsen = 1`);
/// print pixels ∝ ppi² in tests/unwrap.rs) is bounded before a stage allocates: a config that lets a forearm-sized
/// half-cylinder past the finger check, with the finest base cell, is refused in well under a
/// second and 100 MB, naming the key to change, and nothing is written.
#[test]
fn derived_work_is_bounded_before_a_stage_starts() {
    let t = TempDir::new("derived");
    let ply = t.path().join("arm.ply");
    // R = 60 mm, 180° of it, 600 mm long: finger-shaped to a check that allows 1000 mm × 100 mm.
    let pts = (0..20_000u32)
        .map(|i| {
            let a = std::f32::consts::PI * (i % 100) as f32 / 99.0;
            let y = 600.0 * (i / 100) as f32 / 199.0;
            [60.0 * a.cos(), y, 60.0 * a.sin()]
        })
        .collect();
    std::fs::write(&ply, binary_ply(pts)).unwrap();
    let cfg = t.path().join("big.toml");
    let out = t.path().join("out");
    for (tag, extra, expect) in [
        (
            "cells",
            "[unwrap.base]\ncell_mm = 0.05\n",
            "unwrap.base.cell_mm",
        ),
        (
            "landmarks",
            "[unwrap.base]\ncell_mm = 0.5\n[unwrap.flatten]\nlandmarks = 200\ncoarsen = 1\n",
            "unwrap.flatten.landmarks",
        ),
    ] {
        std::fs::write(
            &cfg,
            format!(
                "[finger]\nmax_extent_mm = 1000.0\nmax_radius_mm = 100.0\n\
                 [unwrap]\nmethod = \"surface\"\n{extra}"
            ),
        )
        .unwrap();
        let t0 = std::time::Instant::now();
        let (o, peak_kib) = rollscan_measured(&[
            "--config",
            cfg.to_str().unwrap(),
            "unwrap",
            ply.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
        ]);
        let took = t0.elapsed();
        let e = stderr(&o);
        assert!(!o.status.success(), "{tag}: succeeded\n{e}");
        assert!(
            e.contains("too much work") && e.contains(expect),
            "{tag}: {e}"
        );
        assert!(peak_kib < 100 * 1024, "{tag}: peak RSS {peak_kib} KiB");
        eprintln!("{tag}: refused in {took:?}, peak {peak_kib} KiB");
        assert!(
            entries(&out).iter().all(|d| !d.starts_with("scan")) || entries(&out).is_empty(),
            "{tag}: {:?}",
            entries(&out)
        );
    }
}

#[test]
fn several_scans_run_through_the_pipeline() {
    let t = TempDir::new("many");
    let spool = t.path().join("spool");
    let o = rollscan(&[
        "--config",
        &small(),
        "scan",
        "--count",
        "3",
        "--out",
        spool.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let mut dirs = entries(&spool);
    dirs.sort();
    assert_eq!(dirs.len(), 3, "{dirs:?}");
    let clouds: Vec<Vec<u8>> = dirs
        .iter()
        .map(|d| std::fs::read(spool.join(d).join("cloud.ply")).unwrap())
        .collect();
    assert!(
        clouds[0] != clouds[1] && clouds[1] != clouds[2],
        "captures repeat"
    );
    for d in &dirs {
        let r: serde_json::Value =
            serde_json::from_slice(&std::fs::read(spool.join(d).join("report.json")).unwrap())
                .unwrap();
        assert_eq!(r["decode"]["all"]["fringe_order_errors"], 0, "{d}: {r}");
        assert!(r["unwrap"]["print_ncc"].as_f64().unwrap() > 0.5, "{d}: {r}");
    }
}

/// The classic methods run through `scan` and `replay` as configured and fill the same truth
/// fields of report.json as the default method (grid error, Euclidean variant, minutiae pairs).
#[test]
fn classic_methods_run_through_scan_and_replay() {
    let t = TempDir::new("methods");
    let set = record(t.path());
    for method in ["equidistant", "sphere", "springs"] {
        let cfg = t.path().join(format!("{method}.toml"));
        std::fs::write(
            &cfg,
            format!(
                "[unwrap]\nmethod = \"{method}\"\n{}",
                std::fs::read_to_string(small_rig()).unwrap()
            ),
        )
        .unwrap();
        for mode in ["scan", "replay"] {
            let spool = t.path().join(format!("{method}-{mode}"));
            let mut args = vec!["--config", cfg.to_str().unwrap(), mode];
            if mode == "replay" {
                args.push(set.to_str().unwrap());
            }
            args.extend(["--out", spool.to_str().unwrap()]);
            let o = rollscan(&args);
            assert!(o.status.success(), "{method} {mode}: {}", stderr(&o));
            let r: serde_json::Value = serde_json::from_slice(
                &std::fs::read(only_scan_folder(&spool).join("report.json")).unwrap(),
            )
            .unwrap();
            let u = &r["unwrap"];
            assert_eq!(u["method"], method, "{u}");
            let d = &u["distortion"];
            // Truth-measured, and (for these smooth methods on the pad) well under 10%.
            for k in ["all_pairs", "local_pairs", "euclidean_all_pairs"] {
                let v = d[k].as_f64().unwrap();
                assert!(v > 0.0 && v < 0.10, "{method} {mode}: {k} = {v}");
            }
            assert_eq!(u["minutiae_pairs"].as_array().unwrap().len(), 4, "{u}");
            assert!(
                r["stages"]
                    .as_array()
                    .unwrap()
                    .iter()
                    .any(|s| s["stage"] == format!("unwrap:{method}")),
                "{r}"
            );
        }
    }
}

/// The print ends at the distal segment (`unwrap.print_length_radii`, issue 10): shorter than the
/// whole scanned finger, and still covering the truth print area (no truth grid point unmapped).
#[test]
fn the_print_ends_at_the_distal_segment() {
    let t = TempDir::new("print-length");
    let height = |extra: &str, tag: &str| {
        let cfg = t.path().join(format!("{tag}.toml"));
        let base = std::fs::read_to_string(small_rig()).unwrap();
        std::fs::write(&cfg, format!("{base}\n{extra}")).unwrap();
        let spool = t.path().join(tag);
        let o = rollscan(&[
            "--config",
            cfg.to_str().unwrap(),
            "scan",
            "--out",
            spool.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{tag}: {}", stderr(&o));
        let r: serde_json::Value = serde_json::from_slice(
            &std::fs::read(only_scan_folder(&spool).join("report.json")).unwrap(),
        )
        .unwrap();
        (
            r["unwrap"]["print"]["height_px"].as_u64().unwrap(),
            r["unwrap"]["distortion"]["unmapped_points"]
                .as_u64()
                .unwrap(),
        )
    };
    let (bounded, unmapped) = height("", "default");
    let (whole, _) = height("[unwrap]\nprint_length_radii = 0.0\n", "whole");
    assert!(bounded < whole, "bounded {bounded} px, whole {whole} px");
    assert_eq!(unmapped, 0, "the truth print area must stay in the print");
}
