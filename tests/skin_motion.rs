//! Skin, light and motion on the simulated rig (issue: skin, light and motion): the effects'
//! truth, and the decoder's fidelity under them.

mod common;

use rollscan::app::{decode_report, sim_truth};
use rollscan::config::Config;
use rollscan::hw::sim::SimRig;
use rollscan::pipeline::{Prepared, process};
use rollscan::types::Pixels;

fn small_config(extra: &str) -> Config {
    let base = std::fs::read_to_string(common::small_rig()).unwrap();
    Config::parse(&format!("{base}\n{extra}"), "small-rig+extra.toml").unwrap()
}

fn pixels(p: &Pixels) -> Vec<u16> {
    match p {
        Pixels::U8(v) => v.iter().map(|&x| x as u16).collect(),
        Pixels::U16(v) => v.clone(),
    }
}

/// Each frame of a moving finger is the still finger rendered at that frame's pose: the rig
/// built with the finger placed at truth/motion.json's offset for frame k sees the same surface
/// points, at the same projector coordinates, as the moving rig's frame k (which finds its hits
/// by Newton from the still cast, where the placed rig searches afresh). They differ only on
/// ≤ 0.2% of pixels — mostly where the fresh search gives up on a ray that does meet the surface
/// (flags 1 or 3 vs 0), else on the shadow terminator, where the light's ray grazes the finger
/// and round-off decides (3 vs 1) — and the frames only there and in the blur around them.
#[test]
fn motion_truth_round_trips() {
    use rollscan::hw::sim::render::CameraCast;
    let moving_cfg = small_config(
        "[sim.motion]\ndrift_mm_s = [3.0, -2.0, 1.0]\ntremor_um = 40.0\ntremor_hz = 9.0\n",
    );
    let moving = SimRig::new(&moving_cfg.file.sim, &moving_cfg.file.patterns).unwrap();
    let truth = moving.motion_truth();
    let frames = truth["frames"].as_array().unwrap();
    assert_eq!(frames.len(), moving.pattern_count());
    assert_eq!(frames[0]["offset_mm"], serde_json::json!([0.0, 0.0, 0.0]));
    let last = moving.pattern_count() - 1;
    let total: f64 = moving.motion[last]
        .iter()
        .map(|v| v * v)
        .sum::<f64>()
        .sqrt();
    assert!(total > 0.1, "the finger hardly moved: {total} mm");
    let offset = moving_cfg.file.sim.finger.offset_mm;
    for k in [1, last / 2, last] {
        let d = moving.motion[k];
        let json: Vec<f64> = serde_json::from_value(frames[k]["offset_mm"].clone()).unwrap();
        assert_eq!(json, d.to_vec());
        let placed_cfg = small_config(&format!(
            "[sim.finger]\noffset_mm = [{}, {}, {}]\n",
            offset[0] + d[0],
            offset[1] + d[1],
            offset[2] + d[2]
        ));
        let placed = SimRig::new(&placed_cfg.file.sim, &placed_cfg.file.patterns).unwrap();
        for cam in 0..moving.casts.len() {
            let mv = CameraCast::moved(
                &moving.calibration.cameras[cam].model,
                &moving.calibration.projector.model,
                &moving.finger,
                &moving.albedo,
                &moving.params.skin,
                &nalgebra::Vector3::from(d),
                Some(&moving.casts[cam]),
            );
            let pc = &placed.casts[cam];
            let n = pc.flags.len();
            let (mut flags_differ, mut other_root, mut worst_px, mut worst_mm) = (0, 0, 0f32, 0f32);
            let mut kinds = std::collections::BTreeMap::new();
            for i in 0..n {
                if mv.flags[i] != pc.flags[i] {
                    flags_differ += 1;
                    *kinds.entry((mv.flags[i], pc.flags[i])).or_insert(0usize) += 1;
                    continue;
                }
                if pc.flags[i] & 2 != 0 {
                    let dp = (mv.proj[i][0] - pc.proj[i][0])
                        .abs()
                        .max((mv.proj[i][1] - pc.proj[i][1]).abs());
                    let dx = (0..3)
                        .map(|c| (mv.point[i][c] - pc.point[i][c]).abs())
                        .fold(0f32, f32::max);
                    // The seeded solve can stay on a ridge flank that a crest has come to hide
                    // (another root of the same ray, behind the first): ≤ 0.05% of pixels at
                    // 0.6 mm of motion, documented in docs/simulator.md.
                    if dp > 1e-3 || dx > 1e-4 {
                        other_root += 1;
                        continue;
                    }
                    worst_px = worst_px.max(dp);
                    worst_mm = worst_mm.max(dx);
                }
            }
            assert!(
                flags_differ * 500 <= n && other_root * 2000 <= n,
                "frame {k} camera {cam}: {flags_differ} of {n} pixels flagged differently, \
                 {other_root} on another root"
            );
            eprintln!(
                "frame {k} camera {cam}: {flags_differ} flagged differently (flags moving, \
                 placed: {kinds:?}), {other_root} on another root, the rest within \
                 {worst_px:.1e} px and {worst_mm:.1e} mm"
            );
            let a = pixels(&moving.render(cam, Some(k), 0, 0).pixels);
            let b = pixels(&placed.render(cam, Some(k), 0, 0).pixels);
            // A pixel of different truth reaches its 5 × 5 neighbours through the camera blur.
            let differ = a
                .iter()
                .zip(&b)
                .filter(|(x, y)| x.abs_diff(**y) > 1)
                .count();
            assert!(
                differ <= 25 * (flags_differ + other_root),
                "frame {k} camera {cam}: {differ} of {n} pixels differ by more than 1 DN \
                 ({flags_differ} flagged differently, {other_root} on another root)"
            );
        }
    }
}

/// Without motion and skin keys the frames are those of the renderer before they existed: the
/// small rig's 36 frames hash (FNV-1a over the samples) to the digest in
/// tests/data/still-small-rig.fnv, taken after `rollscan simulate` with this code and with commit
/// 24c80e2's binary (the last without `[sim.skin]`/`[sim.motion]`) wrote byte-identical PNGs
/// (and truth arrays) for the small rig, 2026-12-18.
#[test]
fn a_still_ideal_finger_renders_todays_frames_bit_for_bit() {
    let cfg = small_config("");
    let rig = SimRig::new(&cfg.file.sim, &cfg.file.patterns).unwrap();
    let fs = rig.capture(0);
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    for cam in &fs.frames {
        for f in cam {
            for v in pixels(&f.pixels) {
                h = (h ^ v as u64).wrapping_mul(0x0100_0000_01b3);
            }
        }
    }
    assert_eq!(
        format!("{h:016x}"),
        include_str!("data/still-small-rig.fnv").trim()
    );
}

/// Decode fidelity of the small rig under each effect alone, against truth: measured skin
/// (blue light, d'Eon's profile) and a Fresnel layer keep every fringe order and ≥ 90% of the
/// lit pixels; a profile three times wider than skin's (fine fringes washed out) is not
/// decoded as something else — what is decoded has no order error.
#[test]
fn decode_under_skin_effects() {
    for (tag, extra, min_decoded) in [
        ("ideal", "", 0.9),
        (
            "scatter blue",
            "[sim.skin]\nscatter_scale = 1.0\nlight = \"blue\"\n",
            0.9,
        ),
        ("specular", "[sim.skin]\nspecular_f0 = 0.028\n", 0.9),
        (
            "scatter blue x3",
            "[sim.skin]\nscatter_scale = 3.0\nlight = \"blue\"\n",
            0.0,
        ),
    ] {
        let cfg = small_config(extra);
        let rig = SimRig::new(&cfg.file.sim, &cfg.file.patterns).unwrap();
        let fs = rig.capture(0);
        let prepared = Prepared::new(&fs.calibration, fs.schedule.orientation);
        let result = process(&fs, &prepared, &cfg.process_params()).expect("decode");
        let r = decode_report(&fs, &result, &sim_truth(&rig));
        let a = &r.all;
        eprintln!(
            "{tag}: decoded {:.4}, order errors {}, depth RMS {:.1} µm, ridge ratio {:.3}",
            a.decoded_fraction, a.fringe_order_errors, a.depth_rms_um, a.ridge_amplitude_ratio
        );
        assert_eq!(a.fringe_order_errors, 0, "{tag}");
        assert!(
            a.decoded_fraction >= min_decoded,
            "{tag}: {}",
            a.decoded_fraction
        );
    }
}
