//! Decoding against the simulator's ground truth (issue: simulated rig and phase decoding).

use rollscan::algo::phase::{PatternLevel, PatternSchedule};
use rollscan::app::{decode_report, sim_truth};
use rollscan::config::Config;
use rollscan::hw::sim::SimRig;
use rollscan::pipeline::{Prepared, process};

fn run_full(cfg: &Config) -> (rollscan::app::DecodeReport, rollscan::pipeline::ScanResult) {
    let rig = SimRig::new(&cfg.file.sim, &cfg.file.patterns).expect("rig");
    let fs = rig.capture(0);
    let prepared = Prepared::new(&fs.calibration, fs.schedule.orientation);
    let result = process(&fs, &prepared, &cfg.process_params()).expect("decode");
    (decode_report(&fs, &result, &sim_truth(&rig)), result)
}

fn run(cfg: &Config) -> rollscan::app::DecodeReport {
    run_full(cfg).0
}

/// Fraction of cloud points that have a point of another camera within `radius_mm`: near the
/// seams between cameras only (a thin band), but most of an overlap if it were doubled.
fn cross_camera_neighbour_fraction(cloud: &rollscan::types::PointCloud, radius_mm: f32) -> f64 {
    use kiddo::{ImmutableKdTree, SquaredEuclidean};
    let origin = cloud.origin.as_ref().unwrap();
    let cams = origin.iter().map(|o| o.0).max().unwrap() as usize + 1;
    let per_cam: Vec<Vec<[f32; 3]>> = (0..cams)
        .map(|c| {
            cloud
                .points
                .iter()
                .zip(origin)
                .filter(|(_, o)| o.0 as usize == c)
                .map(|(p, _)| *p)
                .collect()
        })
        .collect();
    let trees: Vec<ImmutableKdTree<f32, 3>> = per_cam
        .iter()
        .map(|p| ImmutableKdTree::new_from_slice(p).unwrap())
        .collect();
    let mut close = 0usize;
    for (ci, pts) in per_cam.iter().enumerate() {
        for p in pts {
            let near = trees
                .iter()
                .enumerate()
                .filter(|(cj, _)| *cj != ci)
                .any(|(_, t)| {
                    let nearest = t.query(p).nearest_one::<SquaredEuclidean<f32>>().execute();
                    nearest.distance < radius_mm * radius_mm
                });
            close += near as usize;
        }
    }
    close as f64 / cloud.len() as f64
}

/// The default rig (σ = 2 DN noise, 4 steps at 1, 8 and 64 periods) meets the decode targets on
/// every camera, not just pooled.
#[test]
fn default_rig_meets_decode_targets() {
    let cfg = Config::load(None).unwrap();
    assert_eq!(cfg.file.sim.render.noise_dn, 2.0);
    let (report, result) = run_full(&cfg);
    // No doubled layers where cameras overlap: only the seams between cameras and the holes one
    // camera fills for another (dark ridge flanks) have another camera's point within 0.1 mm,
    // about 6% of the points. Keeping every camera's points (no overlap removal) puts 98% there.
    let doubled = cross_camera_neighbour_fraction(&result.cloud, 0.1);
    assert!(
        doubled < 0.10,
        "{:.1}% of points have another camera's point within 0.1 mm",
        100.0 * doubled
    );
    let rig = SimRig::new(&cfg.file.sim, &cfg.file.patterns).expect("rig");
    let period = 912.0 / 64.0;
    for (ci, c) in report.cameras.iter().enumerate() {
        let m = &c.metrics;
        let figures = format!("{}: {m:#?}", c.id);
        assert_eq!(m.fringe_order_errors, 0, "{figures}");
        // The decoder now keeps dim, oblique pixels too (98% of the seen ones, against 96.8%
        // with the former fixed 10 DN floor), whose phase is noisier. Over the pixels that floor
        // kept, the coordinate RMS is the old target; over all of them, each pixel's error is what
        // its own modulation predicts, σ_c = √(2/N)·σ/B · period/2π, to within 30% in RMS.
        let phase = &result.cameras[ci].phase;
        let sigma = phase.stats.noise.sigma_dn as f64;
        let (mut se_bright, mut n_bright, mut z2, mut n) = (0f64, 0usize, 0f64, 0usize);
        for (i, &coord) in phase.coord.iter().enumerate() {
            let truth = rig.casts[ci].proj[i][0] as f64;
            if !coord.is_finite() || !truth.is_finite() || rig.casts[ci].flags[i] & 3 != 3 {
                continue;
            }
            let e = coord as f64 - truth;
            let b = phase.modulation[i] as f64;
            if b >= 10.0 {
                se_bright += e * e;
                n_bright += 1;
            }
            let predicted = (0.5f64).sqrt() * sigma / b * period / std::f64::consts::TAU;
            z2 += (e / predicted).powi(2);
            n += 1;
        }
        let rms_bright = (se_bright / n_bright as f64).sqrt();
        let z_rms = (z2 / n as f64).sqrt();
        eprintln!(
            "{}: RMS {rms_bright:.4} px over B ≥ 10 DN, normalised RMS {z_rms:.3}",
            c.id
        );
        assert!(rms_bright <= 0.08, "B ≥ 10 DN: RMS {rms_bright}; {figures}");
        assert!(z_rms <= 1.3, "normalised RMS {z_rms}; {figures}");
        assert!(m.decoded_fraction >= 0.97, "{figures}");
        assert!(m.depth_rms_um <= 15.0, "{figures}");
        // The ridges are in the cloud: the height the decoded points show above the true base
        // surface regresses onto the true ridge height with slope 1 ± 20%.
        assert!((m.ridge_amplitude_ratio - 1.0).abs() <= 0.2, "{figures}");
        // Nothing is decoded where truth says no surface is lit, beyond the blur of a boundary.
        assert!(m.decoded_unseen * 100 < m.pixels_decoded, "{figures}");
    }
}

/// Another scanner's scheme decodes too: 3 steps at 16 periods with a 3-step unit-frequency
/// cue, phase stepping the other way. Its coordinate noise scales with the finest period (4× the
/// default's) and with 1/√steps, so the bound is the default's scaled by 4·√(4/3).
#[test]
fn three_step_sixteen_period_scheme_decodes() {
    let mut cfg = Config::load(None).unwrap();
    cfg.file.patterns = PatternSchedule {
        shift_sign: -1,
        levels: vec![
            PatternLevel {
                periods: 1.0,
                steps: 3,
            },
            PatternLevel {
                periods: 16.0,
                steps: 3,
            },
        ],
        ..PatternSchedule::default()
    };
    let report = run(&cfg);
    let m = &report.all;
    let bound = 0.08 * 4.0 * (4.0f64 / 3.0).sqrt();
    assert_eq!(m.fringe_order_errors, 0, "{m:#?}");
    assert!(
        m.proj_coord_rms_px <= bound,
        "rms {} > {bound}: {m:#?}",
        m.proj_coord_rms_px
    );
    // A ratio of 16 makes the coarse prediction twice as noisy as a ratio of 8: more of the dim,
    // oblique pixels take their order by growth from a trusted neighbour, and a few find none.
    // (With the former fixed thresholds this scheme kept ≥ 90%; data-derived ones keep ~98%.)
    assert!(m.decoded_fraction >= 0.95, "{m:#?}");
}

/// 16-bit frames decode like 8-bit ones (thresholds are fractions of full scale): on the same
/// small rig, the same pixels decode and the finer quantisation is no worse.
#[test]
fn sixteen_bit_frames_decode_like_eight_bit() {
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("tests/data/small-rig.toml");
    let mut cfg = Config::load(Some(&path)).unwrap();
    let m8 = run(&cfg).all;
    cfg.file.sim.render.bit_depth = 16;
    let m16 = run(&cfg).all;
    let figures = format!("8-bit {m8:#?}\n16-bit {m16:#?}");
    assert_eq!(m16.fringe_order_errors, 0, "{figures}");
    assert!(
        (m16.decoded_fraction - m8.decoded_fraction).abs() < 0.01,
        "{figures}"
    );
    assert!(
        m16.proj_coord_rms_px <= m8.proj_coord_rms_px * 1.02,
        "{figures}"
    );
}

/// Thresholds measured from the data: a 3-step + unit-cue scheme at 16 periods and the default
/// scheme, at sensor noise σ = 0.5, 2 and 5 DN. The decoder's noise estimate is within 20% of
/// the simulated σ (with 8-bit quantisation's 1/√12 DN added in quadrature); it keeps ≥ 97% of
/// the pixels truth says are lit and decodable, and makes no fringe-order error.
///
/// "Decodable" comes from truth: the pixel's surface point is seen by camera and projector, and
/// its fine-level modulation in the *noise-free* render of the same scene is at least 3σ (below
/// that no decoder measures its phase to better than ~0.3 rad).
#[test]
fn data_derived_thresholds_across_noise_three_step() {
    let three_step = PatternSchedule {
        levels: vec![
            PatternLevel {
                periods: 1.0,
                steps: 3,
            },
            PatternLevel {
                periods: 16.0,
                steps: 3,
            },
        ],
        ..PatternSchedule::default()
    };
    data_derived_thresholds_across_noise("3-step 1/16", three_step);
}

#[test]
fn data_derived_thresholds_across_noise_default_schedule() {
    data_derived_thresholds_across_noise("default", PatternSchedule::default());
}

/// One rig per schedule: the noise is a render parameter, so the same rig captures the
/// noise-free and the noisy frame sets.
fn data_derived_thresholds_across_noise(name: &str, schedule: PatternSchedule) {
    use rollscan::hw::sim::render::{HIT, LIT};
    let mut cfg = Config::load(None).unwrap();
    cfg.file.patterns = schedule;
    let mut rig = SimRig::new(&cfg.file.sim, &cfg.file.patterns).unwrap();
    let decode = |rig: &SimRig, cfg: &Config| {
        let fs = rig.capture(0);
        let prepared = Prepared::new(&fs.calibration, fs.schedule.orientation);
        let result = process(&fs, &prepared, &cfg.process_params()).expect("decode");
        (decode_report(&fs, &result, &sim_truth(rig)), result)
    };
    // The noise-free render's fine modulation, per camera and pixel.
    let mut clean = cfg.clone();
    clean.file.decode.noise_dn = 0.05;
    rig.params.render.noise_dn = 0.0;
    let (_, clean_result) = decode(&rig, &clean);
    for sigma in [0.5, 2.0, 5.0] {
        rig.params.render.noise_dn = sigma;
        let (report, result) = decode(&rig, &cfg);
        let effective = (sigma * sigma + 1.0 / 12.0).sqrt();
        for (ci, (c, cam)) in report.cameras.iter().zip(&result.cameras).enumerate() {
            let m = &c.metrics;
            let st = &cam.phase.stats;
            let b_true = &clean_result.cameras[ci].phase.modulation;
            let flags = &rig.casts[ci].flags;
            let decodable: Vec<usize> = (0..flags.len())
                .filter(|&i| {
                    flags[i] & (HIT | LIT) == HIT | LIT && b_true[i] as f64 >= 3.0 * effective
                })
                .collect();
            let kept = decodable
                .iter()
                .filter(|&&i| cam.phase.coord[i].is_finite())
                .count() as f64
                / decodable.len() as f64;
            let figures = format!(
                "{name} σ={sigma} {}: kept {kept:.4} of {} decodable\n{m:#?}\n{st:#?}",
                c.id,
                decodable.len()
            );
            eprintln!(
                "{name} σ={sigma} {}: kept {kept:.4} of decodable, {:.4} of seen, order errors {}, noise {:.3} ({:?}, {} px), grown {}",
                c.id,
                m.decoded_fraction,
                m.fringe_order_errors,
                st.noise.sigma_dn,
                st.noise.method,
                st.noise.samples,
                st.counts.decoded_grown
            );
            assert_eq!(m.fringe_order_errors, 0, "{figures}");
            assert!(
                (st.noise.sigma_dn as f64 / effective - 1.0).abs() <= 0.2,
                "noise {} vs {effective}: {figures}",
                st.noise.sigma_dn
            );
            assert!(kept >= 0.97, "{figures}");
        }
    }
}

/// The merge's cosine-grid pre-filter skips only projections that cannot change the outcome:
/// on the default rig and on a bent thumb-sized finger rolled 20° (the small rig: the default's
/// cameras at a quarter of the resolution, so the test stays short), the merged cloud (points,
/// normals, colours, origins) and every view's counts equal the exhaustive merge's, bit for bit —
/// and the filter has something to skip (seams exist: points are seen better elsewhere), so the
/// comparison is not of two untouched paths.
#[test]
fn merge_prefilter_equals_the_exhaustive_merge() {
    use rollscan::algo::merge::{merge_views, merge_views_exhaustive};
    use rollscan::pipeline::{decode_all, merge_inputs};
    let small = include_str!("data/small-rig.toml");
    let bent = "[sim.finger]\nhalf_width_mm = 10.5\nhalf_thickness_mm = 8.5\nbend_deg = 10.0\n\
                roll_deg = 20.0\npitch_deg = 5.0\n";
    for (name, text) in [
        ("default", String::new()),
        ("bent, rolled", format!("{small}\n{bent}")),
    ] {
        let cfg = Config::parse(&text, "merge.toml").unwrap();
        let rig = SimRig::new(&cfg.file.sim, &cfg.file.patterns).expect("rig");
        let fs = rig.capture(0);
        let prepared = Prepared::new(&fs.calibration, fs.schedule.orientation);
        let params = cfg.process_params();
        let (cameras, _) = decode_all(&fs, &prepared, &params).expect("decode");
        let views = merge_inputs(&fs, &cameras);
        let (fast, fast_counts) = merge_views(&views, &params.merge);
        let (slow, slow_counts) = merge_views_exhaustive(&views, &params.merge);
        assert_eq!(fast_counts, slow_counts, "{name}");
        assert!(
            slow_counts.iter().all(|c| c.seen_better_elsewhere > 100),
            "{name}: {slow_counts:?}"
        );
        let bits = |v: &[[f32; 3]]| v.iter().flatten().map(|c| c.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&fast.points), bits(&slow.points), "{name}: points");
        assert_eq!(
            bits(fast.normals.as_ref().unwrap()),
            bits(slow.normals.as_ref().unwrap()),
            "{name}: normals"
        );
        assert_eq!(fast.colors, slow.colors, "{name}: colours");
        assert_eq!(fast.origin, slow.origin, "{name}: origins");
        eprintln!("{name}: {} points, counts {slow_counts:?}", slow.len());
    }
}
