//! The fingerprint formats against their reference implementations (fixtures from
//! scripts/fixtures/formats_reference.py in tests/data/formats/: NBIS's WSQ codec, the nistitl
//! parser, plyfile), and a scan of the small rig written in every format.

use crate::common::*;
use rollscan::formats::{an2k, finger::FingerPosition, iso19794, wsq};
use std::path::{Path, PathBuf};

fn data(name: &str) -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("tests/data/formats")
        .join(name)
}

fn gray(name: &str) -> (u32, u32, Vec<u8>) {
    let png = rollscan::output::read_gray_png(&std::fs::read(data(name)).unwrap()).unwrap();
    assert_eq!(png.bit_depth, 8, "{name}");
    (png.width, png.height, png.samples8)
}

fn json(name: &str) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(data(name)).unwrap()).unwrap()
}

fn max_diff(a: &[u8], b: &[u8]) -> u8 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| x.abs_diff(*y)).max().unwrap()
}

/// Encoding matches NBIS's quality at the same rate; each side decodes the other's files to
/// within one gray level of the other's decoder.
#[test]
fn wsq_interoperates_with_the_reference_codec() {
    let reference = json("wsq.json");
    for name in ["print", "synthetic"] {
        let r = &reference["images"][name];
        let (w, h, px) = gray(&format!("{name}.png"));
        // Our round trip against NBIS's at 0.75 bpp.
        let ours = wsq::encode(&px, w, h, 500, 0.75, None).unwrap();
        let back = wsq::decode(&ours).unwrap();
        let psnr = wsq::psnr(&px, &back.pixels);
        let nbis_psnr = r["nbis_psnr_db"].as_f64().unwrap();
        let nbis_bytes = r["nbis_bytes"].as_f64().unwrap();
        eprintln!(
            "{name}: rollscan {psnr:.4} dB {} B, NBIS {nbis_psnr:.4} dB {nbis_bytes} B",
            ours.len()
        );
        assert!(
            psnr >= nbis_psnr - 0.5,
            "{name}: PSNR {psnr:.3} dB vs NBIS {nbis_psnr:.3} dB"
        );
        let ratio = ours.len() as f64 / nbis_bytes;
        assert!(
            (0.9..1.1).contains(&ratio),
            "{name}: {} vs {nbis_bytes} bytes",
            ours.len()
        );
        // The committed rollscan-written file is what rollscan writes today, and NBIS's
        // decoding of it equals ours to a gray level.
        let committed = std::fs::read(data(&format!("{name}.rollscan.wsq"))).unwrap();
        assert!(
            ours == committed,
            "{name}: the encoder's output changed since the fixture"
        );
        let (_, _, nbis_of_ours) = gray(&format!("{name}.rollscan.wsq.nbis.png"));
        assert!(max_diff(&back.pixels, &nbis_of_ours) <= 1, "{name}");
        // NBIS-written files decode with rollscan to within a gray level of NBIS's decoder.
        let theirs =
            wsq::decode(&std::fs::read(data(&format!("{name}.nbis.wsq"))).unwrap()).unwrap();
        assert_eq!((theirs.width, theirs.height, theirs.ppi), (w, h, Some(500)));
        let (_, _, nbis_of_theirs) = gray(&format!("{name}.nbis.wsq.png"));
        let d = max_diff(&theirs.pixels, &nbis_of_theirs);
        assert!(d <= 1, "{name}: {d} gray levels from NBIS's decoding");
    }
}

/// Malformed WSQ: every cut, a flipped marker, impossible sizes and table damage are refused
/// with an error, never a panic; a header claiming 65 535 × 65 535 is refused before anything
/// its size is allocated.
#[test]
fn malformed_wsq_is_refused_with_clear_errors() {
    let good = std::fs::read(data("synthetic.rollscan.wsq")).unwrap();
    assert!(wsq::decode(&good).is_ok());
    for cut in (0..good.len())
        .step_by(97)
        .chain([good.len() - 1, good.len() - 2])
    {
        assert!(wsq::decode(&good[..cut]).is_err(), "cut at {cut}");
    }
    let sof = good.windows(2).position(|w| w == [0xff, 0xa2]).unwrap();
    let patched = |at: usize, bytes: &[u8]| {
        let mut b = good.clone();
        b[at..at + bytes.len()].copy_from_slice(bytes);
        b
    };
    let e = wsq::decode(&patched(sof + 6, &[0xff, 0xff, 0xff, 0xff]))
        .unwrap_err()
        .to_string();
    assert!(e.contains("65535 × 65535"), "{e}");
    let e = wsq::decode(&patched(sof + 6, &[0, 0]))
        .unwrap_err()
        .to_string();
    assert!(e.contains("× 0") || e.contains("0 ×"), "{e}");
    // A smaller frame than the data: the blocks overrun the subbands.
    let e = wsq::decode(&patched(sof + 6, &[1, 0, 1, 0]))
        .unwrap_err()
        .to_string();
    assert!(e.contains("coefficients"), "{e}");
    // Not WSQ, and a marker outside WSQ's range.
    assert!(matches!(
        wsq::decode(b"\x89PNG"),
        Err(wsq::WsqError::NotWsq)
    ));
    let e = wsq::decode(&patched(2, &[0xff, 0xd8]))
        .unwrap_err()
        .to_string();
    assert!(e.contains("FFD8"), "{e}");
    // A Huffman table with an all-ones code.
    let dht = good.windows(2).position(|w| w == [0xff, 0xa6]).unwrap();
    let mut bits = [0u8; 16];
    bits[0] = 2; // two 1-bit codes: 0 and 1, the second all ones
    let e = wsq::decode(&patched(dht + 5, &bits))
        .unwrap_err()
        .to_string();
    assert!(e.contains("Huffman"), "{e}");
    // Damage anywhere in the tables or data: an error or an image, never a panic.
    for at in (2..good.len()).step_by(53) {
        let mut b = good.clone();
        b[at] ^= 0x5a;
        let _ = wsq::decode(&b);
    }
    // The command line names the file; a huge claimed size costs no memory.
    let t = TempDir::new("wsq-bad");
    let bad = t.path().join("huge.wsq");
    std::fs::write(&bad, patched(sof + 6, &[0xff, 0xff, 0xff, 0xff])).unwrap();
    let out = t.path().join("out.png");
    let (o, kib) =
        rollscan_measured(&["wsq", bad.to_str().unwrap(), "--out", out.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("huge.wsq"), "{}", stderr(&o));
    assert!(!out.exists());
    assert!(kib < 60_000, "peak RSS {kib} KiB");
    // A resolution outside its bound is refused naming the flag.
    let src = data("synthetic.png");
    let o = rollscan(&[
        "wsq",
        src.to_str().unwrap(),
        "--ppi",
        "0",
        "--out",
        out.to_str().unwrap(),
    ]);
    assert!(
        !o.status.success() && stderr(&o).contains("--ppi 0"),
        "{}",
        stderr(&o)
    );
    assert!(!out.exists());
}

/// The committed rollscan-written transaction as the nistitl parser read it, field by field,
/// and as rollscan's reader reads it.
#[test]
fn an2k_agrees_with_the_reference_parser_field_by_field() {
    let bytes = std::fs::read(data("scan.an2")).unwrap();
    let records = an2k::decode(&bytes).unwrap();
    let reference = json("an2k_nistitl.json");
    let refs = reference["records"].as_array().unwrap();
    assert_eq!(records.len(), refs.len());
    for (r, want) in records.iter().zip(refs) {
        assert_eq!(r.kind as u64, want["type"].as_u64().unwrap());
        let fields = want["fields"].as_object().unwrap();
        // Every field nistitl saw, and no other (plus the header, which it reads as LEN).
        assert_eq!(fields.len(), r.fields.len() + 1, "Type-{}", r.kind);
        for (tag, v) in fields {
            let tag: u16 = tag.parse().unwrap();
            if tag == 1 {
                let len: usize = v[0][0].as_str().unwrap().parse().unwrap();
                let head = format!("{}.001:", r.kind);
                let start = bytes
                    .windows(head.len())
                    .position(|w| w == head.as_bytes())
                    .unwrap();
                let end = start + len;
                assert_eq!(bytes[end - 1], an2k::FS, "Type-{} LEN {len}", r.kind);
                continue;
            }
            if let Some(n) = v.get("binary_bytes") {
                assert_eq!(r.get(tag).unwrap().len() as u64, n.as_u64().unwrap());
                continue;
            }
            let ours = r.items(tag).unwrap();
            let theirs: Vec<Vec<String>> = v
                .as_array()
                .unwrap()
                .iter()
                .map(|sf| {
                    sf.as_array()
                        .unwrap()
                        .iter()
                        .map(|i| i.as_str().unwrap().to_string())
                        .collect()
                })
                .collect();
            assert_eq!(ours, theirs, "{}.{tag:03}", r.kind);
        }
    }
    // The labels a receiver needs: version, finger, impression, size and the WSQ image.
    let t14 = &records[1];
    assert_eq!(records[0].string(2).unwrap(), "0502");
    assert_eq!(
        t14.string(13).unwrap(),
        FingerPosition::LeftMiddle.code().to_string()
    );
    assert_eq!(t14.string(3).unwrap(), "25");
    assert_eq!(t14.string(11).unwrap(), "WSQ20");
    let img = wsq::decode(t14.get(999).unwrap()).unwrap();
    assert_eq!(img.width.to_string(), t14.string(6).unwrap());
    assert_eq!(img.height.to_string(), t14.string(7).unwrap());
    // Re-encoding what was read gives the same bytes.
    assert!(an2k::encode(&records) == bytes);
    // Damage: every cut is refused, and a record count that lies is named.
    for cut in (1..bytes.len()).step_by(211) {
        assert!(an2k::decode(&bytes[..cut]).is_err(), "cut at {cut}");
    }
    let lie = String::from_utf8_lossy(&bytes[..200]).replace("1\x1f1\x1e14", "1\x1f2\x1e14");
    let mut b = lie.into_bytes();
    b.extend_from_slice(&bytes[200..]);
    let e = an2k::decode(&b).unwrap_err().to_string();
    assert!(e.contains("CNT"), "{e}");
}

/// The ISO record of the same scan says what the AN2K one says.
#[test]
fn iso_record_round_trips_and_agrees_with_the_an2k_record() {
    let bytes = std::fs::read(data("scan.fir")).unwrap();
    let reps = iso19794::decode(&bytes).unwrap();
    assert_eq!(reps.len(), 1);
    let r = &reps[0];
    let t14 = an2k::decode(&std::fs::read(data("scan.an2")).unwrap()).unwrap()[1].clone();
    assert_eq!(r.finger, FingerPosition::LeftMiddle);
    assert_eq!(r.impression.to_string(), t14.string(3).unwrap());
    assert_eq!(r.width.to_string(), t14.string(6).unwrap());
    assert_eq!(r.height.to_string(), t14.string(7).unwrap());
    assert_eq!(r.ppi, 500);
    assert_eq!(r.compression, iso19794::Compression::Wsq);
    assert!(r.data == t14.get(999).unwrap());
    assert!(iso19794::encode(&reps).unwrap() == bytes);
    let mut b = bytes.clone();
    b[4] = b'0';
    b[5] = b'1';
    assert!(
        iso19794::decode(&b)
            .unwrap_err()
            .to_string()
            .contains("version")
    );
}

/// cloud.ply's print coordinates as plyfile reads them.
#[test]
fn print_coordinates_in_cloud_ply_read_as_the_reference_reader_reads_them() {
    let r = json("ply_plyfile.json");
    let bytes = std::fs::read(data("scan-cloud.ply")).unwrap();
    let (cloud, extra) = rollscan::ply::read_ply_with(&bytes, &["print_u", "print_v"]).unwrap();
    assert_eq!(cloud.len() as u64, r["count"].as_u64().unwrap());
    let names: Vec<&str> = r["properties"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    assert_eq!(&names[names.len() - 2..], ["print_u", "print_v"]);
    let fin: Vec<usize> = (0..cloud.len())
        .filter(|&i| extra[0][i].is_finite())
        .collect();
    assert_eq!(fin.len() as u64, r["finite_print_coords"].as_u64().unwrap());
    assert_eq!(fin[0] as u64, r["first_finite_index"].as_u64().unwrap());
    for (k, want) in r["first_finite"].as_array().unwrap().iter().enumerate() {
        for c in 0..2 {
            assert_eq!(extra[c][fin[k]] as f64, want[c].as_f64().unwrap());
        }
    }
    let sum: f64 = fin.iter().map(|&i| extra[0][i] as f64).sum();
    assert!((sum - r["print_u_sum"].as_f64().unwrap()).abs() < 1e-6 * sum.abs());
}

/// A scan in every format: the files agree with each other and with the print, the finger is
/// on every one, the print coordinates land on the print's ridges, and the mesh's texture
/// coordinates put each point where cloud.ply does.
#[test]
fn a_scan_writes_every_format_consistently() {
    let t = TempDir::new("formats");
    let cfg = t.path().join("rig.toml");
    let mut text = std::fs::read_to_string(small_rig()).unwrap();
    text.push_str(
        "\n[output]\nformats = [\"png\", \"wsq\", \"an2k\", \"iso19794-4\", \"obj\"]\n\
         ridges_ply = true\n[output.records]\nsource_agency = \"TEST\"\n",
    );
    std::fs::write(&cfg, text).unwrap();
    let spool = t.path().join("spool");
    let o = rollscan(&[
        "--config",
        cfg.to_str().unwrap(),
        "scan",
        "--finger",
        "right-ring",
        "--out",
        spool.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", stderr(&o));
    let dir = spool.join(&entries(&spool)[0]);
    let read = |n: &str| std::fs::read(dir.join(n)).unwrap();
    let report: serde_json::Value = serde_json::from_slice(&read("report.json")).unwrap();
    assert_eq!(report["finger_position"]["name"], "right-ring");
    assert_eq!(report["finger_position"]["code"], 4);
    let png = rollscan::output::read_gray_png(&read("print.png")).unwrap();
    let (w, h) = (png.width as usize, png.height as usize);
    // WSQ: the print, compressed.
    let d = wsq::decode(&read("print.wsq")).unwrap();
    assert_eq!(
        (d.width as usize, d.height as usize),
        (w.max(256), h.max(256))
    );
    let crop: Vec<u8> = (0..h)
        .flat_map(|y| d.pixels[y * d.width as usize..][..w].to_vec())
        .collect();
    let p = wsq::psnr(&png.samples8, &crop);
    assert!(p > 30.0, "WSQ PSNR {p:.2} dB");
    assert!(d.comments.iter().any(|c| c.contains("right-ring")));
    // AN2K and ISO: the same finger and image.
    let rec = an2k::decode(&read("print.an2")).unwrap();
    assert_eq!(rec[1].string(13).unwrap(), "4");
    assert_eq!(rec[1].string(4).unwrap(), "TEST");
    assert!(rec[1].get(999).unwrap() == read("print.wsq").as_slice());
    let iso = iso19794::decode(&read("print.fir")).unwrap();
    assert_eq!(iso[0].finger, FingerPosition::RightRing);
    assert!(iso[0].data == read("print.wsq"));

    // Print coordinates: the print is dark on ridges (ridges.ply blue) and light in valleys.
    let (cloud, uv) =
        rollscan::ply::read_ply_with(&read("cloud.ply"), &["print_u", "print_v"]).unwrap();
    let ridges = rollscan::ply::read_ply(&read("ridges.ply")).unwrap();
    let colors = ridges.colors.unwrap();
    let at = |x: f32, y: f32| -> Option<f64> {
        let (xi, yi) = (x.round() as isize, y.round() as isize);
        if xi < 0 || yi < 0 || xi as usize >= w || yi as usize >= h {
            return None;
        }
        let g = png.samples8[yi as usize * w + xi as usize];
        (g != 255).then_some(g as f64)
    };
    let (mut agree, mut n) = (0usize, 0usize);
    for i in 0..cloud.len() {
        let Some(g) = at(uv[0][i], uv[1][i]) else {
            continue;
        };
        let ridge = colors[i][2] > colors[i][0];
        agree += ((g < 128.0) == ridge) as usize;
        n += 1;
    }
    let frac = agree as f64 / n as f64;
    eprintln!("print coordinates: ridge/valley agreement {frac:.3} over {n} points");
    assert!(
        n > cloud.len() / 2,
        "{n} of {} points on the print",
        cloud.len()
    );
    assert!(
        frac > 0.8,
        "ridge/valley agreement {frac:.3} over {n} points"
    );

    // The mesh: texture coordinates in the OBJ convention (t up) against cloud.ply's, for
    // points within 0.05 mm of a vertex (a print offset of at most 1 px at 500 ppi).
    let obj = String::from_utf8(read("mesh.obj")).unwrap();
    assert!(
        String::from_utf8(read("mesh.mtl"))
            .unwrap()
            .contains("map_Kd print.png")
    );
    let (mut v, mut vt, mut faces) = (Vec::new(), Vec::new(), 0usize);
    for line in obj.lines() {
        let f: Vec<&str> = line.split_whitespace().collect();
        match f.first() {
            Some(&"v") => v.push([1, 2, 3].map(|k| f[k].parse::<f64>().unwrap())),
            Some(&"vt") => vt.push([1, 2].map(|k| f[k].parse::<f64>().unwrap())),
            Some(&"f") => {
                faces += 1;
                for c in &f[1..] {
                    let (a, b) = c.split_once('/').unwrap();
                    assert_eq!(a, b);
                    assert!(a.parse::<usize>().unwrap() <= v.len());
                }
            }
            _ => {}
        }
    }
    assert_eq!(v.len(), vt.len());
    assert!(faces > 1000, "{faces} faces");
    let verts: Vec<[f32; 3]> = v.iter().map(|p| p.map(|c| c as f32)).collect();
    let tree = rollscan::algo::knn::KnnIndex::new(&verts).unwrap();
    let mut errs = Vec::new();
    for (i, p) in cloud.points.iter().enumerate() {
        if !uv[0][i].is_finite() {
            continue;
        }
        let (k, d2) = tree.nearest(p, 1)[0];
        if d2 > 0.05f32.powi(2) {
            continue;
        }
        let [s, tt] = vt[k as usize];
        let (x, y) = (s * w as f64 - 0.5, (1.0 - tt) * h as f64 - 0.5);
        errs.push((x - uv[0][i] as f64).hypot(y - uv[1][i] as f64));
    }
    errs.sort_by(f64::total_cmp);
    assert!(errs.len() > 200, "{} points near a vertex", errs.len());
    let med = errs[errs.len() / 2];
    let p95 = errs[errs.len() * 95 / 100];
    eprintln!("mesh texture coordinates vs cloud.ply: median {med:.3} px, 95th {p95:.3} px");
    assert!(
        med < 1.0 && p95 < 2.0,
        "median {med:.2} px, 95th {p95:.2} px"
    );
}
