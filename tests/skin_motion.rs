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
    let reference = truth["reference_pattern"].as_u64().unwrap() as usize;
    assert_eq!(
        reference, 10,
        "the middle of the 64-period level's frames 8–11"
    );
    assert_eq!(
        frames[reference]["offset_mm"],
        serde_json::json!([0.0, 0.0, 0.0])
    );
    let last = moving.pattern_count() - 1;
    let total: f64 = moving.motion[0].iter().map(|v| v * v).sum::<f64>().sqrt();
    assert!(total > 0.1, "the finger hardly moved: {total} mm");
    let offset = moving_cfg.file.sim.finger.offset_mm;
    for k in [0, last / 2, last] {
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
                    // (another root of the same ray, behind the first): ≤ 0.1% of pixels at
                    // 0.6 mm of motion, documented in docs/algorithms.md.
                    if dp > 1e-3 || dx > 1e-4 {
                        other_root += 1;
                        continue;
                    }
                    worst_px = worst_px.max(dp);
                    worst_mm = worst_mm.max(dx);
                }
            }
            assert!(
                flags_differ * 500 <= n && other_root * 1000 <= n,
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
/// (and truth arrays) for the small rig, 2026-12-18. Re-taken 2026-12-22 when the ridge field's
/// spiral terms became one complex product (`RidgeField::phase`, equal to the sum of angles
/// modulo 2π within 1e-11 rad: its unit test): 82 of the 3,060,630 samples changed, all in one
/// 3×3 spot of cam-right around column 262, row 138, the blur of one ray whose Newton iteration
/// wanders and was within 1.5e-8 mm of converging after its 12 steps — it converged by chance
/// before and misses now. Every other sample of every frame is unchanged; the truth moves by
/// rounding only (grid surface points by ≤ 1 ulp, one base normal by 2e-9, minutia directions
/// by 1e-16 rad). Re-taken 2026-12-25 when the lens distortion came to be inverted with its
/// analytic Jacobian (`Distortion::remove`, tested against central differences; the rays move
/// in their last bits): 138 of the 2,949,120 samples changed, in two 3×3 spots — cam-centre
/// around column 262, row 148 and cam-right around column 264, row 127 — each the blur of one
/// ray that missed the finger before and hits it now (truth flags 0 → 3, depth ~109 mm): rays
/// of the same wandering Newton iteration as above. Every other sample and every other truth
/// depth is unchanged.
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

/// The decoder's motion estimate (the median signed order residual per level transition,
/// `motion_px`) is ≈ 0 for a still finger and follows the truth for a drifting one: the median
/// shift of the true projector coordinate, pixel by pixel, between the two levels' mid-frame
/// poses, over the decoded pixels (measured: within 2% on the centre camera, 20–35% high on the
/// side ones, where the pixels slide across the shaded ridges). Past `decode.max_motion_px` the decode fails naming the motion; a tremor's frames
/// that no longer fit one sinusoid are masked (`inconsistent_frames`), not decoded wrong.
#[test]
fn motion_is_measured_from_the_data_and_refused_past_the_limit() {
    use rollscan::hw::sim::render::CameraCast;
    let decode = |extra: &str, limit: f32| {
        let mut cfg = small_config(extra);
        cfg.file.decode.max_motion_px = limit;
        let rig = SimRig::new(&cfg.file.sim, &cfg.file.patterns).unwrap();
        let fs = rig.capture(0);
        let prepared = Prepared::new(&fs.calibration, fs.schedule.orientation);
        let out = process(&fs, &prepared, &cfg.process_params());
        (rig, fs, out)
    };
    // Still: below 0.1 px on every camera and transition.
    let (_, _, still) = decode("", 2.0);
    for c in &still.unwrap().cameras {
        let m = &c.phase.stats.motion_px;
        assert!(
            m.iter().all(|v| v.abs() < 0.1),
            "{}: still finger {m:?}",
            c.id
        );
    }
    // Drifting 3 mm/s toward the cameras: about 2 px between levels (limit off to see it).
    let (rig, _, drift) = decode("[sim.motion]\ndrift_mm_s = [0.0, 0.0, 3.0]\n", 0.0);
    let drift = drift.unwrap();
    let steps = 4; // the small rig's schedule: 1, 8, 64 periods × 4 steps
    let mid = |level: usize| {
        let (a, b) = (rig.motion[level * steps + 1], rig.motion[level * steps + 2]);
        nalgebra::Vector3::new(a[0] + b[0], a[1] + b[1], a[2] + b[2]) * 0.5
    };
    let axis = 0; // vertical fringes: the projector's u
    for (ci, c) in drift.cameras.iter().enumerate() {
        let cam = &rig.calibration.cameras[ci].model;
        let casts: Vec<CameraCast> = (0..3)
            .map(|l| {
                CameraCast::moved(
                    cam,
                    &rig.calibration.projector.model,
                    &rig.finger,
                    &rig.albedo,
                    &rig.params.skin,
                    &mid(l),
                    Some(&rig.casts[ci]),
                )
            })
            .collect();
        for k in 1..3 {
            let mut d: Vec<f32> = (0..casts[0].flags.len())
                .filter(|&i| {
                    // Over the pixels the estimate is taken from (those decoded).
                    c.phase.coord[i].is_finite()
                        && casts[k].flags[i] & 2 != 0
                        && casts[k - 1].flags[i] & 2 != 0
                })
                .map(|i| casts[k].proj[i][axis] - casts[k - 1].proj[i][axis])
                .collect();
            let n = d.len() / 2;
            let truth = *d.select_nth_unstable_by(n, f32::total_cmp).1;
            let est = c.phase.stats.motion_px[k - 1];
            eprintln!(
                "{}: levels {} → {}: estimated {est:+.3} px, true {truth:+.3} px",
                c.id,
                k - 1,
                k
            );
            // The centre camera reads within 2%; the side cameras, whose pixels slide across
            // the ridges (and their shading) as the finger comes closer, 20–35% high.
            assert!(
                (est - truth).abs() <= 0.4 * truth.abs() + 0.1 && est * truth > 0.0,
                "{}: levels {} → {}: estimated {est} px, true {truth} px",
                c.id,
                k - 1,
                k
            );
        }
    }
    // Faster than the limit allows: the decode fails and says why.
    let (_, _, fast) = decode("[sim.motion]\ndrift_mm_s = [0.0, 0.0, 10.0]\n", 2.0);
    let e = fast.err().expect("a 10 mm/s drift decoded").to_string();
    assert!(
        e.contains("the finger moved during the capture") && e.contains("decode.max_motion_px = 2"),
        "{e}"
    );
    // A 30 µm tremor: what is decoded has no wrong order, the rest is masked by cause (26
    // wrong orders without the decoder's region rule, `decode.min_region_px = 1`).
    let (rig, fs, tremor) = decode("[sim.motion]\ntremor_um = 30.0\n", 2.0);
    let tremor = tremor.unwrap();
    let r = decode_report(&fs, &tremor, &sim_truth(&rig));
    let count = |f: fn(&rollscan::algo::phase::DecodeCounts) -> usize| -> usize {
        tremor
            .cameras
            .iter()
            .map(|c| f(&c.phase.stats.counts))
            .sum()
    };
    let (frames, specks) = (
        count(|c| c.inconsistent_frames),
        count(|c| c.unconfirmed_order),
    );
    eprintln!(
        "tremor 30 µm: decoded {:.3}, order errors {}, inconsistent frames {frames}, \
         unconfirmed {specks}",
        r.all.decoded_fraction, r.all.fringe_order_errors
    );
    assert!(frames > 0 && specks > 0);
    assert_eq!(r.all.fringe_order_errors, 0);
    assert!(r.all.decoded_fraction >= 0.9, "{}", r.all.decoded_fraction);
}

/// The presets: "typical" decodes ≥ 90% of the lit pixels with no wrong fringe order (24 of
/// 83,550 decoded on the small rig before the decoder's region rule: specks near the moving
/// finger's edges); "hard" moves beyond the limit and the scan fails saying so; an unknown name
/// is refused naming the key; a key set in the file wins over the preset's.
#[test]
fn presets_typical_decodes_and_hard_is_refused() {
    let e = Config::parse("[sim]\npreset = \"bright\"\n", "x.toml")
        .err()
        .unwrap()
        .to_string();
    assert!(e.contains("sim.preset") && e.contains("typical"), "{e}");
    let own = small_config("[sim]\npreset = \"typical\"\n[sim.render]\nambient_dn = 3.0\n");
    assert_eq!(own.file.sim.render.ambient_dn, 3.0);
    assert_eq!(own.file.sim.skin.scatter_scale, 1.0);
    for (preset, ok) in [("typical", true), ("hard", false)] {
        let cfg = small_config(&format!("[sim]\npreset = \"{preset}\"\n"));
        let rig = SimRig::new(&cfg.file.sim, &cfg.file.patterns).unwrap();
        let fs = rig.capture(0);
        let prepared = Prepared::new(&fs.calibration, fs.schedule.orientation);
        match process(&fs, &prepared, &cfg.process_params()) {
            Ok(result) => {
                let r = decode_report(&fs, &result, &sim_truth(&rig));
                let a = &r.all;
                let motion: Vec<&Vec<f32>> = result
                    .cameras
                    .iter()
                    .map(|c| &c.phase.stats.motion_px)
                    .collect();
                eprintln!(
                    "{preset}: decoded {:.4}, order errors {}, depth RMS {:.1} µm, ridge ratio \
                     {:.3}, motion {motion:?}",
                    a.decoded_fraction,
                    a.fringe_order_errors,
                    a.depth_rms_um,
                    a.ridge_amplitude_ratio
                );
                assert!(ok, "{preset}: decoded although it moved past the limit");
                assert_eq!(a.fringe_order_errors, 0, "{preset}");
                assert!(
                    a.decoded_fraction >= 0.9,
                    "{preset}: {}",
                    a.decoded_fraction
                );
            }
            Err(e) => {
                eprintln!("{preset}: {e}");
                assert!(!ok, "{preset}: {e}");
                assert!(
                    e.to_string()
                        .contains("the finger moved during the capture"),
                    "{e}"
                );
            }
        }
    }
}

/// The scattering-bias correction (`decode.scatter_variance_mm2`), on the default rig's right
/// camera at full resolution under blue light (the ridges 16 px apart, where the texture
/// resolves their ripple): against truth it lowers the projector-coordinate error of the
/// pixels it corrects and the depth error of the camera; with no scattering to correct, the
/// same variance makes them worse (so the value is a property of skin, not a free gain); 0
/// leaves the decode as it was, bit for bit.
#[test]
fn the_scattering_bias_is_corrected_from_the_texture() {
    let camera = "[[sim.cameras]]\nid = \"cam-right\"\nwidth = 1280\nheight = 1024\nfx = 3900.0\n\
        fy = 3900.0\ncx = 639.5\ncy = 511.5\n\
        distortion = { k1 = -0.05, k2 = 0.02, p1 = 0.0002, p2 = -0.0001, k3 = 0.0 }\n\
        position_mm = [77.78174593052022, 0.0, 77.78174593052023]\n\
        look_at_mm = [0.0, 0.0, 0.0]\nup = [-1.0, 0.0, 0.0]\n";
    let run = |skin: &str, variance: f64| {
        let cfg = Config::parse(
            &format!("{camera}{skin}[decode]\nscatter_variance_mm2 = {variance}\n"),
            "one-camera.toml",
        )
        .unwrap();
        let rig = SimRig::new(&cfg.file.sim, &cfg.file.patterns).unwrap();
        let fs = rig.capture(0);
        let prepared = Prepared::new(&fs.calibration, fs.schedule.orientation);
        let result = process(&fs, &prepared, &cfg.process_params()).expect("decode");
        let r = decode_report(&fs, &result, &sim_truth(&rig));
        let cast = &rig.casts[0];
        let phase = &result.cameras[0].phase;
        (
            r.all,
            phase.coord.clone(),
            phase.stats.scatter,
            cast.proj.clone(),
        )
    };
    let blue = "[sim.skin]\nlight = \"blue\"\nscatter_scale = 1.0\n";
    let (off, c_off, none, truth) = run(blue, 0.0);
    assert_eq!(none.corrected, 0);
    let (on, c_on, done, _) = run(blue, 0.0137);
    // The pixels the correction touched, before and after, against the true coordinate.
    let (mut before, mut after, mut n) = (0f64, 0f64, 0usize);
    for i in 0..c_on.len() {
        if c_on[i].is_finite() && c_on[i] != c_off[i] && truth[i][0].is_finite() {
            before += ((c_off[i] - truth[i][0]) as f64).powi(2);
            after += ((c_on[i] - truth[i][0]) as f64).powi(2);
            n += 1;
        }
    }
    let (before, after) = ((before / n as f64).sqrt(), (after / n as f64).sqrt());
    eprintln!(
        "blue: corrected {} px (shift RMS {:.3} px): their coordinate RMS {before:.3} → \
         {after:.3} px; camera depth RMS {:.1} → {:.1} µm, ridge ratio {:.3} → {:.3}",
        done.corrected,
        done.shift_rms_px,
        off.depth_rms_um,
        on.depth_rms_um,
        off.ridge_amplitude_ratio,
        on.ridge_amplitude_ratio
    );
    assert!(
        n as f64 > 0.99 * done.corrected as f64,
        "{n} of {}",
        done.corrected
    );
    assert!(
        n as f64 > 0.8 * off.pixels_decoded as f64,
        "{n} of {}",
        off.pixels_decoded
    );
    // Measured: 0.224 → 0.173 px, 45.4 → 41.3 µm, ridges ×1.53 → ×1.10 (the grazing-lit
    // flank, 15% of this camera's pixels, keeps most of its error: docs/algorithms.md).
    assert!(after < 0.85 * before, "{before:.3} → {after:.3} px");
    assert!(on.depth_rms_um < 0.95 * off.depth_rms_um);
    assert!((on.ridge_amplitude_ratio - 1.0).abs() < (off.ridge_amplitude_ratio - 1.0).abs());
    assert_eq!(on.pixels_decoded, off.pixels_decoded);
    // No scattering: the correction has nothing true to remove.
    let (ideal, _, _, _) = run("", 0.0);
    let (wrong, _, _, _) = run("", 0.0137);
    eprintln!(
        "no scattering: depth RMS {:.1} µm, {:.1} µm with the correction",
        ideal.depth_rms_um, wrong.depth_rms_um
    );
    assert!(wrong.depth_rms_um > ideal.depth_rms_um);
}

/// Depth of field (`[sim.render] aperture_mm`, `focus_mm`): each pixel's fringes keep the
/// Gaussian transfer exp(−ω²(σ² − σ₀²)/2) of the extra blur its depth gives it, at the fringe
/// frequency ω it sees (from the true projector coordinate's image gradient), against the same
/// capture through a pinhole (measured within 0.003 in each σ bin); and the decode keeps every
/// fringe order. The lens is extreme (20 mm pupil, the small rig's pixels 4× the default
/// rig's) so the finger spans σ 0.5–1.4 px. (Without sensor noise one dim silhouette pixel,
/// B = 3.4 DN, mixing light blurred from either side of the turning surface, decoded 11.9 px
/// off: the noise-scaled floors are then only `decode.min_modulation`.)
#[test]
fn defocus_lowers_modulation_by_the_blur_at_each_depth() {
    let decode = |extra: &str| {
        let cfg = small_config(&format!("[sim.render]\n{extra}"));
        let rig = SimRig::new(&cfg.file.sim, &cfg.file.patterns).unwrap();
        let fs = rig.capture(0);
        let prepared = Prepared::new(&fs.calibration, fs.schedule.orientation);
        let result = process(&fs, &prepared, &cfg.process_params()).expect("decode");
        let r = decode_report(&fs, &result, &sim_truth(&rig));
        (rig, fs, result, r)
    };
    let (_, _, sharp, _) = decode("");
    let (rig, fs, blurred, report) = decode("aperture_mm = 20.0\nfocus_mm = 104.0\n");
    eprintln!(
        "defocused: decoded {:.4}, order errors {}, depth RMS {:.1} µm",
        report.all.decoded_fraction, report.all.fringe_order_errors, report.all.depth_rms_um
    );
    let proj = &fs.calibration.projector.model;
    let finest = fs.schedule.levels.last().unwrap().periods;
    let period = fs.schedule.extent(proj.width, proj.height) / finest;
    let sigma0 = rig.params.render.blur_px;
    // Per σ bin: (Σ measured ratio, Σ predicted ratio, pixels).
    let edges = [0.5, 0.8, 1.1, 1.4, f64::INFINITY];
    let mut bins = vec![(0f64, 0f64, 0usize); edges.len() - 1];
    for (cam, cast) in rig.casts.iter().enumerate() {
        let sigma = rig.defocus[cam].as_ref().expect("a lens");
        let w = cast.width as usize;
        let (bs, bb) = (&sharp.cameras[cam].phase, &blurred.cameras[cam].phase);
        for (i, &s) in sigma
            .iter()
            .enumerate()
            .take(cast.proj.len() - w - 1)
            .skip(w + 1)
        {
            let c = |j: usize| cast.proj[j][0] as f64;
            let (gx, gy) = ((c(i + 1) - c(i - 1)) / 2.0, (c(i + w) - c(i - w)) / 2.0);
            if !(bs.coord[i].is_finite()
                && bb.coord[i].is_finite()
                && gx.is_finite()
                && gy.is_finite())
            {
                continue;
            }
            let omega = std::f64::consts::TAU * gx.hypot(gy) / period;
            let s = s as f64;
            let predicted = (-omega * omega * (s * s - sigma0 * sigma0) / 2.0).exp();
            let k = edges.partition_point(|&e| e <= s) - 1;
            bins[k].0 += (bb.modulation[i] / bs.modulation[i]) as f64;
            bins[k].1 += predicted;
            bins[k].2 += 1;
        }
    }
    let mut checked = 0;
    for (k, (m, p, n)) in bins.iter().enumerate() {
        if *n < 500 {
            continue;
        }
        let (m, p) = (m / *n as f64, p / *n as f64);
        eprintln!(
            "σ {:.1}–{:.1} px: {n} px, modulation ×{m:.3}, Gaussian transfer ×{p:.3}",
            edges[k],
            edges[k + 1]
        );
        assert!(
            (m - p).abs() < 0.05,
            "σ bin {k}: measured ×{m:.3}, predicted ×{p:.3}"
        );
        checked += 1;
    }
    assert!(checked >= 3, "the finger spans too few depths: {bins:?}");
    assert_eq!(report.all.fringe_order_errors, 0);
}

/// "typical" skin, light and lens on the default rig (1280 × 1024 cameras, where the print is
/// made; the small rig's ridges are 4 px apart), the finger held still — its 0.3 mm/s drift and
/// 10 µm tremor are the small rig's tests above (rendering every frame at its pose takes ~75 s
/// here); on this rig they take the height print's NCC from 0.899 to 0.865 and the decoded share
/// from 95.8% to 94.1% (docs/algorithms.md, "Fidelity"): no wrong fringe order, ≥ 90% decoded, and
/// a print that correlates with the true ridge pattern at ≥ 0.8 (and not with its mirror image).
/// The print is the `fused` signal, and each of its parts is measured too: the height alone and
/// the texture alone must print the ridges (≥ 0.8 and ≥ 0.7), and their fusion must beat both.
#[test]
fn typical_skin_on_the_default_rig_prints_above_0_8() {
    let cfg = Config::parse(
        "[sim]\npreset = \"typical\"\n[sim.motion]\ndrift_mm_s = [0.0, 0.0, 0.0]\ntremor_um = 0.0\n\
         [unwrap]\nridge_signal = \"fused\"\n",
        "typical-still.toml",
    )
    .unwrap();
    let scanner = rollscan::app::SimScanner::new(&cfg, None).unwrap();
    let (_, _, _, report) = scanner.scan(&cfg, 0).unwrap();
    let d = &report.decode.as_ref().unwrap().all;
    let u = report.unwrap.as_ref().expect("a print");
    let (ncc, mirrored) = (u.print_ncc.unwrap(), u.print_ncc_mirrored.unwrap());
    let (height, texture) = (u.print_ncc_height.unwrap(), u.print_ncc_texture.unwrap());
    eprintln!(
        "typical, still, default rig: decoded {:.4}, order errors {}, depth RMS {:.1} µm, \
         print NCC fused {ncc:.3} (mirrored {mirrored:.3}), height {height:.3}, texture \
         {texture:.3}, {:?}",
        d.decoded_fraction, d.fringe_order_errors, d.depth_rms_um, u.fusion
    );
    assert_eq!(d.fringe_order_errors, 0);
    assert!(d.decoded_fraction >= 0.9, "{}", d.decoded_fraction);
    assert!(
        height >= 0.8 && texture >= 0.7,
        "height {height}, texture {texture}"
    );
    assert!(ncc >= 0.8 && ncc > height && ncc > texture, "{ncc}");
    assert!(mirrored < 0.3, "{mirrored}");
}
