//! `rollscan import` (issue 9): OpenCV-written calibrations read to the numbers OpenCV wrote, a
//! simulated frame set exported as BMP/TIFF frames with an OpenCV YAML/XML calibration imports
//! back and replays to the same cloud bit for bit, and malformed inputs are refused naming the
//! file and field, with nothing written.

use crate::common::*;
use rollscan::import::calibration::rig_to_filestorage;
use rollscan::import::filestorage::{self, Node};
use std::path::{Path, PathBuf};

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/opencv")
        .join(name)
}

fn expected() -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(data("expected.json")).unwrap()).unwrap()
}

fn nums(v: &serde_json::Value) -> Vec<f64> {
    v.as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_f64().unwrap())
        .collect()
}

fn k_of(m: &rollscan::algo::camera::Pinhole) -> Vec<f64> {
    vec![m.fx, 0.0, m.cx, 0.0, m.fy, m.cy, 0.0, 0.0, 1.0]
}

fn d_of(m: &rollscan::algo::camera::Pinhole, n: usize) -> Vec<f64> {
    let d = m.distortion;
    [d.k1, d.k2, d.p1, d.p2, d.k3, d.k4, d.k5, d.k6][..n].to_vec()
}

/// Files written by OpenCV 5 (scripts/fixtures/opencv_calibration.py) read to exactly the
/// numbers it wrote, YAML and XML alike, float32 matrices included.
#[test]
fn opencv_written_calibrations_read_to_the_same_numbers() {
    let exp = expected();
    for ext in ["yml", "xml"] {
        let path = data(&format!("rig.{ext}"));
        let cal = rollscan::import::read_calibration(&path, "camera").unwrap();
        assert_eq!(cal.cameras.len(), 2);
        for (name, dev) in std::iter::once(("projector", &cal.projector))
            .chain(cal.cameras.iter().map(|c| (c.id.as_str(), c)))
        {
            let e = &exp["rig"][name];
            let m = &dev.model;
            assert_eq!(k_of(m), nums(&e["K"]), "{ext} {name} K");
            let d = nums(&e["D"]);
            assert_eq!(d_of(m, d.len()), d, "{ext} {name} D");
            let r: Vec<f64> = (0..9).map(|i| m.rotation[(i / 3, i % 3)]).collect();
            assert_eq!(r, nums(&e["R"]), "{ext} {name} R");
            assert_eq!(
                m.translation_mm.iter().copied().collect::<Vec<_>>(),
                nums(&e["T"]),
                "{ext} {name} T"
            );
            let size = nums(&e["size"]);
            assert_eq!((m.width as f64, m.height as f64), (size[0], size[1]));
        }
    }
    // The stereo layouts: the projector's pose relative to the camera is what was written.
    let s = &exp["stereo"];
    for file in ["stereo.yml", "stereo.xml", "slstudio.xml"] {
        let cal = rollscan::import::read_calibration(&data(file), "cam-a").unwrap();
        let (c, p) = (&cal.cameras[0].model, &cal.projector.model);
        assert_eq!(cal.cameras[0].id, "cam-a");
        assert_eq!(k_of(c), nums(&s["K1"]), "{file}");
        assert_eq!(k_of(p), nums(&s["K2"]), "{file}");
        assert_eq!(d_of(c, 5), nums(&s["D1"]), "{file}");
        assert_eq!(d_of(p, 4), nums(&s["D2"]), "{file}");
        // R_cp = R_p · R_cᵀ, T_cp = t_p − R_cp · t_c, whatever world frame the import chose.
        let r_cp = p.rotation * c.rotation.transpose();
        let t_cp = p.translation_mm - r_cp * c.translation_mm;
        let (re, te) = (nums(&s["R"]), nums(&s["T"]));
        for i in 0..9 {
            assert!((r_cp[(i / 3, i % 3)] - re[i]).abs() < 1e-12, "{file} R");
        }
        for i in 0..3 {
            assert!((t_cp[i] - te[i]).abs() < 1e-9, "{file} T");
        }
        // The world frame: the camera looks along −Z from +Z, with +Y up in its image.
        assert!(
            c.rotation[(2, 2)] == -1.0 && c.rotation[(1, 1)] == -1.0,
            "{file}"
        );
        assert_eq!((p.width, p.height), (912, 1140), "{file}");
    }
}

/// Each malformed calibration is refused naming the file and the key.
#[test]
fn malformed_calibrations_name_the_file_and_key() {
    let t = TempDir::new("bad-calib");
    let good = std::fs::read_to_string(data("rig.yml")).unwrap();
    let cases: [(&str, String, &str); 7] = [
        (
            "unknown",
            good.replacen("image_width: 912", "image_widht: 912", 1),
            "projector.image_widht: unknown key",
        ),
        (
            "missing-t",
            good.replacen("   T: !!opencv-matrix", "   X: !!opencv-matrix", 1),
            "projector.X: unknown key",
        ),
        (
            "not-rotation",
            good.replacen(
                "data: [ 1., 0., 0., 0., 0.91308894031230825",
                "data: [ 2., 0., 0., 0., 0.91308894031230825",
                1,
            ),
            "projector.R: not a rotation",
        ),
        (
            "size",
            good.replacen("image_width: 912", "image_width: 100000000", 1),
            "projector.image_width: must be an integer in [1, 65536]",
        ),
        (
            "fx",
            good.replacen("data: [ 2500., 0., 455.5", "data: [ -2500., 0., 455.5", 1),
            "projector.camera_matrix: fx",
        ),
        ("garbage", "%YAML:1.0\nK: [ 1, 2\n".into(), "unterminated"),
        // Found by the fuzzer: a key no XML element can carry, which would also have been a
        // camera folder name in the frame set.
        (
            "bad-id",
            good.replacen("cam-b:", "\"../cam b\":", 1),
            "not a device id",
        ),
    ];
    for (tag, text, want) in cases {
        let p = t.path().join(format!("{tag}.yml"));
        std::fs::write(&p, text).unwrap();
        let e = rollscan::import::read_calibration(&p, "camera")
            .unwrap_err()
            .to_string();
        assert!(
            e.contains(&format!("{tag}.yml")) && e.contains(want),
            "{tag}: {e}"
        );
    }
}

/// Writes a frame with the `image` crate in the format of `ext`.
fn write_image(path: &Path, f: &rollscan::types::Frame) {
    use rollscan::types::Pixels;
    match &f.pixels {
        Pixels::U8(v) => image::GrayImage::from_raw(f.width, f.height, v.clone())
            .unwrap()
            .save(path)
            .unwrap(),
        Pixels::U16(v) => {
            image::ImageBuffer::<image::Luma<u16>, _>::from_raw(f.width, f.height, v.clone())
                .unwrap()
                .save(path)
                .unwrap()
        }
    }
}

/// Records the small rig and exports its frames (`ext`) and calibration (`yml`/`xml`) as another
/// system would hand them over: one folder per camera, names without leading zeros.
fn export(dir: &Path, ext: &str, calib_ext: &str) -> (PathBuf, PathBuf, PathBuf) {
    let set = record_small(dir, 5);
    let loaded = rollscan::hw::replay::read_frameset(&set).unwrap();
    let src = dir.join("export");
    for (cam, frames) in loaded
        .frames
        .calibration
        .cameras
        .iter()
        .zip(&loaded.frames.frames)
    {
        std::fs::create_dir_all(src.join(&cam.id)).unwrap();
        for (k, f) in frames.iter().enumerate() {
            write_image(&src.join(&cam.id).join(format!("frame{k}.{ext}")), f);
        }
    }
    let tree = rig_to_filestorage(&loaded.frames.calibration);
    let text = if calib_ext == "yml" {
        filestorage::to_yaml(&tree)
    } else {
        filestorage::to_xml(&tree)
    };
    let calib = dir.join(format!("calib.{calib_ext}"));
    std::fs::write(&calib, text).unwrap();
    (set, src, calib)
}

fn replay_cloud(set: &Path, spool: &Path) -> Vec<u8> {
    let o = rollscan(&[
        "--config",
        &small(),
        "replay",
        set.to_str().unwrap(),
        "--out",
        spool.to_str().unwrap(),
        "--no-unwrap",
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let e = entries(spool);
    assert_eq!(e.len(), 1);
    let c = std::fs::read(spool.join(&e[0]).join("cloud.ply")).unwrap();
    std::fs::remove_dir_all(spool).unwrap();
    c
}

/// BMP frames + YAML and TIFF frames + XML: imported, the set replays to the same cloud.ply,
/// byte for byte, as the original recording.
#[test]
fn an_exported_set_imports_back_and_replays_to_the_same_cloud() {
    for (ext, calib_ext) in [("bmp", "yml"), ("tiff", "xml")] {
        let t = TempDir::new(&format!("import-{ext}"));
        let (set, src, calib) = export(t.path(), ext, calib_ext);
        let imported = t.path().join("imported");
        let o = rollscan(&[
            "import",
            src.to_str().unwrap(),
            "--calibration",
            calib.to_str().unwrap(),
            "--schedule",
            "4-step:1,8,64",
            "--out",
            imported.to_str().unwrap(),
        ]);
        assert!(o.status.success(), "{ext}: {}", stderr(&o));
        let manifest = std::fs::read_to_string(imported.join("frameset.toml")).unwrap();
        assert!(manifest.contains("source = \"imported\""));
        assert!(!manifest.contains("timestamp_us"), "no invented timestamps");
        let spool = t.path().join("spool");
        let a = replay_cloud(&set, &spool);
        let b = replay_cloud(&imported, &spool);
        assert!(
            a == b,
            "{ext}: the imported set's cloud differs from the original's"
        );
    }
}

/// Bad frame folders are refused naming the file or camera, and nothing is written.
#[test]
fn bad_frame_folders_are_refused_and_nothing_is_written() {
    let t = TempDir::new("import-bad");
    let (_, src, calib) = export(t.path(), "bmp", "yml");
    let run_with = |src: &Path, schedule: &str, extra: &[&str]| {
        let out = t.path().join("out");
        let mut args = vec![
            "import".to_string(),
            src.display().to_string(),
            "--calibration".into(),
            calib.display().to_string(),
            "--schedule".into(),
            schedule.into(),
            "--out".into(),
            out.display().to_string(),
        ];
        args.extend(extra.iter().map(|s| s.to_string()));
        let a: Vec<&str> = args.iter().map(String::as_str).collect();
        let o = rollscan(&a);
        assert!(!o.status.success(), "succeeded: {args:?}");
        assert!(!out.exists(), "left {}", out.display());
        assert!(
            entries(t.path()).iter().all(|e| !e.starts_with(".out")),
            "{:?}",
            entries(t.path())
        );
        stderr(&o)
    };
    let run = |src: &Path, extra: &[&str]| run_with(src, "4-step:1,8,64", extra);
    let case = |tag: &str, edit: &dyn Fn(&Path)| -> PathBuf {
        let c = t.path().join(tag);
        copy_tree(&src, &c);
        edit(&c);
        c
    };
    let missing = case("missing", &|d| {
        std::fs::remove_file(d.join("cam-left/frame3.bmp")).unwrap()
    });
    let e = run(&missing, &[]);
    assert!(
        e.contains("camera \"cam-left\": 11 frame files") && e.contains("12 patterns"),
        "{e}"
    );
    let renamed = case("renamed", &|d| {
        std::fs::write(d.join("cam-left/frame3.bmp"), b"not an image").unwrap()
    });
    let e = run(&renamed, &[]);
    assert!(
        e.contains("frame3.bmp") && e.contains("not a readable image"),
        "{e}"
    );
    let small = case("small", &|d| {
        image::GrayImage::new(32, 16)
            .save(d.join("cam-centre/frame0.bmp"))
            .unwrap()
    });
    let e = run(&small, &[]);
    assert!(
        e.contains("frame0.bmp") && e.contains("32×16") && e.contains("320×256"),
        "{e}"
    );
    let deep = case("deep", &|d| {
        image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::new(320, 256)
            .save(d.join("cam-right/frame0.png"))
            .unwrap();
        std::fs::remove_file(d.join("cam-right/frame0.bmp")).unwrap();
    });
    let e = run(&deep, &[]);
    assert!(
        e.contains("frame0.png") && e.contains("16-bit") && e.contains("one bit depth"),
        "{e}"
    );
    let e = run(&src, &["--frames", "cam-x=*.bmp"]);
    assert!(e.contains("no camera \"cam-x\""), "{e}");
    let e = run_with(&src, "3-step:8,64", &[]);
    assert!(e.contains("--schedule") && e.contains("coarsest"), "{e}");
}

/// A colour frame becomes gray by Rec. 601 luma (the rule docs/import.md states).
#[test]
fn colour_frames_become_luma() {
    let t = TempDir::new("luma");
    let p = t.path().join("c.png");
    image::RgbImage::from_pixel(4, 2, image::Rgb([200, 100, 50]))
        .save(&p)
        .unwrap();
    let f =
        rollscan::import::frames::read_frame(&p, (4, 2), rollscan::import::frames::GrayRule::Luma)
            .unwrap();
    let want = (0.299f64 * 200.0 + 0.587 * 100.0 + 0.114 * 50.0).round() as u8;
    assert_eq!(f.pixels, rollscan::types::Pixels::U8(vec![want; 8]));
    // PGM and 16-bit TIFF read as they are.
    let pgm = t.path().join("g.pgm");
    image::GrayImage::from_pixel(4, 2, image::Luma([77]))
        .save(&pgm)
        .unwrap();
    let f = rollscan::import::frames::read_frame(
        &pgm,
        (4, 2),
        rollscan::import::frames::GrayRule::Luma,
    )
    .unwrap();
    assert_eq!(f.pixels, rollscan::types::Pixels::U8(vec![77; 8]));
    let tif = t.path().join("d.tif");
    image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_pixel(4, 2, image::Luma([40_000]))
        .save(&tif)
        .unwrap();
    let f = rollscan::import::frames::read_frame(
        &tif,
        (4, 2),
        rollscan::import::frames::GrayRule::Luma,
    )
    .unwrap();
    assert_eq!(f.pixels, rollscan::types::Pixels::U16(vec![40_000; 8]));
    let _ = Node::Int(0);
}
