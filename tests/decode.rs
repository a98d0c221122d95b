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
    for c in &report.cameras {
        let m = &c.metrics;
        let figures = format!("{}: {m:#?}", c.id);
        assert_eq!(m.fringe_order_errors, 0, "{figures}");
        assert!(m.proj_coord_rms_px <= 0.08, "{figures}");
        assert!(m.decoded_fraction >= 0.95, "{figures}");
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
    // A ratio of 16 needs twice the coarse-level modulation of a ratio of 8 to fix orders as
    // reliably (phase::level_min_modulation), so fewer of the dim, oblique pixels qualify.
    assert!(m.decoded_fraction >= 0.90, "{m:#?}");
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
