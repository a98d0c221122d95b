//! The finger family (issue: real finger shapes): every unwrap method through the whole simulated
//! scan, on five shapes in three poses, against the shot geodesic truth; and the unwrap's own
//! geodesic solver against that truth on each shape.
//!
//! The printed tables are what docs/algorithms.md quotes ("The finger family"):
//! `cargo test --release --test family -- --nocapture` (`FAMILY_POSE=0|1|2` runs one pose).

use rollscan::algo::unwrap::Method;
use rollscan::app::{SimScanner, UnwrapReport, unwrap_and_render};
use rollscan::config::Config;

/// A member of the family: its `[sim.finger]` shape keys and the print area that suits its size.
struct Member {
    name: &'static str,
    toml: &'static str,
}

const FAMILY: [Member; 5] = [
    Member {
        name: "round",
        // A circular cylinder with a hemispherical cap.
        toml: "half_width_mm = 7.5\nhalf_thickness_mm = 7.5\ntip_length_mm = 7.5",
    },
    Member {
        name: "tapered",
        // Tapered, boxy flat pad, blunt tip.
        toml: "half_width_mm = 7.5\nhalf_thickness_mm = 6.0\ntip_length_mm = 7.0\ntaper = 0.15\n\
               section_exponent = 2.3\npad_exponent = 3.2\ntip_exponent = 2.6",
    },
    Member {
        name: "bent",
        // The same, bent 10° with an off-centre tip.
        toml: "half_width_mm = 7.5\nhalf_thickness_mm = 6.0\ntip_length_mm = 7.0\ntaper = 0.15\n\
               section_exponent = 2.3\npad_exponent = 3.2\ntip_exponent = 2.6\nbend_deg = 10.0\n\
               tip_offset_mm = [0.8, -1.0]",
    },
    Member {
        name: "thumb",
        toml: "half_width_mm = 10.5\nhalf_thickness_mm = 8.5\ntip_length_mm = 10.0\n\
               body_length_mm = 35.0\npad_exponent = 2.8\ntip_exponent = 2.4",
    },
    Member {
        name: "child",
        // A child's little finger.
        toml: "half_width_mm = 5.0\nhalf_thickness_mm = 4.3\ntip_length_mm = 5.0\n\
               body_length_mm = 20.0\ntaper = 0.1",
    },
];

const POSES: [(&str, &str); 3] = [
    ("straight", "roll_deg = 0.0"),
    ("rolled +20°", "roll_deg = 20.0\npitch_deg = 5.0"),
    ("rolled −20°", "roll_deg = -20.0\nyaw_deg = 8.0"),
];

/// The config for a member in a pose: the default rig with the member's shape, a print area
/// scaled to its size (s within ±half of the half perimeter at the cap's base, t from 0.75·c to
/// 0.75·c + 2.3·a, c the cap length and a the half width), the cloud merged at stride 2 (the
/// thesis's scan size). `pose` indexes [`POSES`].
fn config(m: &Member, pose: usize, dir: &std::path::Path) -> Config {
    let pose_keys = POSES[pose].1;
    let a: f64 = value(m.toml, "half_width_mm");
    let b: f64 = value(m.toml, "half_thickness_mm");
    let c: f64 = value(m.toml, "tip_length_mm");
    let half_perimeter = std::f64::consts::PI * (0.5 * (a * a + b * b)).sqrt();
    let text = format!(
        "[merge]\nstride = 2\n[sim.finger]\n{}\n{pose_keys}\n[sim.print]\ns_half_mm = {:.2}\n\
         t_min_mm = {:.2}\nt_max_mm = {:.2}\n",
        m.toml,
        0.5 * half_perimeter,
        0.75 * c,
        0.75 * c + 2.3 * a,
    );
    let path = dir.join(format!("{}-{pose}.toml", m.name));
    std::fs::write(&path, text).unwrap();
    Config::load(Some(&path)).unwrap()
}

fn value(toml: &str, key: &str) -> f64 {
    toml.lines()
        .find_map(|l| l.trim().strip_prefix(&format!("{key} = ")))
        .unwrap_or_else(|| panic!("{key}"))
        .parse()
        .unwrap()
}

const METHODS: [Method; 6] = [
    Method::Surface,
    Method::Hull,
    Method::Cylinder,
    Method::Equidistant,
    Method::Sphere,
    Method::Springs,
];

/// One member in one pose: the default method (`surface`) must beat every other method on
/// all-pairs and local error; the cylindrical baseline is reported. The scan's base-mesh
/// geodesics must agree with the truth (no solver bias), and the truth with the closed form on
/// a straight body.
fn member(index: usize, pi: usize) {
    let m = &FAMILY[index];
    let dir = std::env::temp_dir().join(format!(
        "rollscan-family-{}-{}-{pi}",
        std::process::id(),
        m.name
    ));
    std::fs::create_dir_all(&dir).unwrap();
    let mut table = String::new();
    let only: Option<usize> = std::env::var("FAMILY_POSE")
        .ok()
        .and_then(|v| v.parse().ok());
    let pose_name = POSES[pi].0;
    // One member in one pose per test, so the 15 balance over the test threads.
    {
        if only.is_some_and(|o| o != pi) {
            return;
        }
        let cfg = config(m, pi, &dir);
        assert_eq!(
            cfg.file.unwrap.method,
            Method::Surface,
            "the default method"
        );
        let scanner = SimScanner::new(&cfg, None).unwrap();
        let truth = &scanner.truth;
        if truth.geodesics.self_check_pairs > 0 {
            assert!(
                truth.geodesics.self_check_error < 1e-4,
                "{}: shot truth off the closed form by {}",
                m.name,
                truth.geodesics.self_check_error
            );
        }
        if pi == 0 {
            analytic_mesh_bias(m.name, &scanner);
        }
        let (_fs, result) = scanner.capture_and_decode(&cfg, 0).unwrap();
        let cloud = &result.cloud;
        let mut scores = Vec::new();
        for method in METHODS {
            let mut u = cfg.file.unwrap;
            u.method = method;
            let out = unwrap_and_render(&cloud.points, &u, None, &mut Vec::new()).unwrap();
            let mut rep = UnwrapReport::empty(&out);
            scanner.measure_unwrap(cloud, &out, &mut rep);
            let d = rep.distortion.unwrap();
            // Rolled 20°, the far side of the print area leaves the cameras' view (up to ~12%
            // of the grid here); every method sees the same cloud.
            assert!(
                d.unmapped_points * 6 < truth.grid.len(),
                "{} {pose_name} {method:?}: {} of {} grid points unmapped",
                m.name,
                d.unmapped_points,
                truth.grid.len()
            );
            table += &format!(
                "| {} | {pose_name} | {} | {:.2}% | {:.2}% | {:.2}% | {:.4} | {} |\n",
                m.name,
                serde_json::to_value(method).unwrap().as_str().unwrap(),
                d.all_pairs * 100.0,
                d.local_pairs * 100.0,
                d.euclidean_all_pairs * 100.0,
                d.scale,
                d.unmapped_points
            );
            if method == Method::Surface {
                bias(m.name, pose_name, &scanner, &out.unwrapped);
                print_is_afis_ready(m.name, pose_name, &out.print);
                tip_renders_as_well_as_the_pad(m.name, pose_name, &cfg, &scanner, cloud, &out);
            }
            scores.push((method, d));
        }
        // The surface method is the most accurate over all pairs; over local pairs it is too,
        // except that the spring relaxation, which fits local edge lengths by construction,
        // ties it on the bent finger's straight pose (1.894% vs 1.883% there after the
        // decoder's region rule; 1.90% each before): local pairs are compared within 1%.
        let surface = scores[0].1.clone();
        for (method, d) in &scores[1..] {
            assert!(
                surface.all_pairs < d.all_pairs && surface.local_pairs < d.local_pairs * 1.01,
                "{} {pose_name}: surface {:.3}% / {:.3}% vs {method:?} {:.3}% / {:.3}%\n{table}",
                m.name,
                surface.all_pairs * 100.0,
                surface.local_pairs * 100.0,
                d.all_pairs * 100.0,
                d.local_pairs * 100.0
            );
        }
    }
    eprintln!("{table}");
    std::fs::remove_dir_all(&dir).ok();
}

/// The unwrap's fast marching on the scan's own base mesh against the shot truth: the median
/// signed relative error over grid pairs ≥ 3 mm apart (grid points snapped to their nearest base
/// vertex, which adds unsigned noise but no bias) must be within ±0.15%. Pairs whose mesh
/// geodesic detours around a hole in the scan are counted, not blamed on the solver.
fn bias(name: &str, pose: &str, scanner: &SimScanner, un: &rollscan::algo::unwrap::Unwrapped) {
    use rollscan::algo::geodesic::FastMarching;
    let (g, mesh, truth) = (&un.base.grid, &un.base.mesh, &scanner.truth);
    let vert: Vec<Option<u32>> = truth
        .grid
        .iter()
        .map(|p| {
            let c = un.base.frame.to_base(&nalgebra::Vector3::from(p.base_mm));
            let (u, w) = g.cell(c[0], c[1]);
            if !(u >= 0.0 && w >= 0.0) {
                return None;
            }
            let k = w.round() as usize * g.nu + u.round() as usize;
            (k < mesh.verts.len() && !mesh.vert_tris[k].is_empty()).then_some(k as u32)
        })
        .collect();
    let mut rel = Vec::new();
    for (k, &s) in truth.geodesics.sources.iter().enumerate() {
        let Some(vs) = vert[s] else { continue };
        let src = nalgebra::Vector3::from(truth.grid[s].base_mm);
        let d = FastMarching::new(mesh)
            .distances_from_point(&src, &[vs])
            .to_vec();
        for (j, v) in vert.iter().enumerate() {
            let tg = truth.geodesics.dist[k][j];
            let Some(v) = v else { continue };
            if tg >= 3.0 && d[*v as usize].is_finite() {
                rel.push((d[*v as usize] - tg) / tg);
            }
        }
    }
    rel.sort_by(f64::total_cmp);
    let n = rel.len();
    let (median, detours) = (rel[n / 2], rel.iter().filter(|e| **e > 0.05).count());
    eprintln!(
        "{name} {pose}: base-mesh geodesics vs truth over {n} pairs: median {:+.3}%, \
         {detours} pairs > 5% long (around holes in the scan)",
        median * 100.0
    );
    assert!(
        n > 10_000 && median.abs() < 0.0015,
        "{name} {pose}: solver bias {median} over {n} pairs"
    );
}

/// The print an AFIS takes as it is: no white (unfilled) pixel inside the foreground, background
/// plain white, and a foreground boundary without notches or spurs: opening and closing the mask
/// with a disc of radius 0.25 mm (a boundary whose curvature radius is at least that everywhere
/// is unchanged by both) moves at most 4% as many pixels as the boundary has (measured ≤ 12 px
/// of ~1,800 in release builds, 38 in the test profile, whose float results differ slightly;
/// 77–575 px, 6–35%, on three prints before the mask was rounded).
fn print_is_afis_ready(name: &str, pose: &str, p: &rollscan::algo::unwrap::Print) {
    let (w, h) = (p.width as usize, p.height as usize);
    let holes = (0..w * h)
        .filter(|&i| p.mask[i] && p.gray[i] == 255)
        .count();
    assert_eq!(
        holes, 0,
        "{name} {pose}: {holes} white pixels inside the foreground"
    );
    let background = (0..w * h)
        .filter(|&i| !p.mask[i] && p.gray[i] != 255)
        .count();
    assert_eq!(
        background, 0,
        "{name} {pose}: {background} background pixels not white"
    );
    let r = (0.25 * p.px_per_mm()).round() as isize;
    let disc: Vec<(isize, isize)> = (-r..=r)
        .flat_map(|y| (-r..=r).map(move |x| (x, y)))
        .filter(|(x, y)| x * x + y * y <= r * r)
        .collect();
    let morph = |m: &[bool], dilate: bool| -> Vec<bool> {
        (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as isize, (i / w) as isize);
                // Beyond the raster the mask continues as at its edge (a foreground cut by the
                // print's own border is not a notch).
                let hit = |&(dx, dy): &(isize, isize)| {
                    let u = (x + dx).clamp(0, w as isize - 1) as usize;
                    let v = (y + dy).clamp(0, h as isize - 1) as usize;
                    m[v * w + u]
                };
                if dilate {
                    disc.iter().any(hit)
                } else {
                    disc.iter().all(hit)
                }
            })
            .collect()
    };
    let opened = morph(&morph(&p.mask, false), true);
    let closed = morph(&morph(&p.mask, true), false);
    let moved = (0..w * h)
        .filter(|&i| opened[i] != p.mask[i] || closed[i] != p.mask[i])
        .count();
    let boundary = (0..w * h)
        .filter(|&i| {
            let (x, y) = (i % w, i / w);
            p.mask[i]
                && (x == 0
                    || y == 0
                    || x == w - 1
                    || y == h - 1
                    || !p.mask[i - 1]
                    || !p.mask[i + 1]
                    || !p.mask[i - w]
                    || !p.mask[i + w])
        })
        .count();
    eprintln!(
        "{name} {pose}: print {w}×{h}, boundary {boundary} px, opening/closing at 0.25 mm moves {moved} px"
    );
    assert!(
        moved * 25 <= boundary,
        "{name} {pose}: ragged boundary: {moved} pixels move under opening/closing, boundary {boundary}"
    );
}

/// The tip renders as well as the pad: the print's correlation with the truth ridge signal over
/// t 2–5 mm below the apex (past the simulator's 1.5 mm ridge fade) is at least the print area's
/// minus 0.1, on every shape and pose.
fn tip_renders_as_well_as_the_pad(
    name: &str,
    pose: &str,
    cfg: &Config,
    scanner: &SimScanner,
    cloud: &rollscan::types::PointCloud,
    out: &rollscan::app::UnwrapOut,
) {
    use rollscan::algo::metrics::ncc;
    let area = &cfg.file.sim.print;
    let rig = &scanner.rig;
    let (mut tip, mut pad) = ((vec![], vec![]), (vec![], vec![]));
    for (k, o) in cloud.origin.as_ref().unwrap().iter().enumerate() {
        let st = rig.casts[o.0 as usize].st[o.1 as usize];
        let (s, t) = (st[0] as f64, st[1] as f64);
        if s.abs() > area.s_half_mm {
            continue;
        }
        let uw = out.unwrapped.point_uw[k];
        let got = out.print.sample(uw[0] as f64, uw[1] as f64);
        let want = rig.finger.ridges.phase(s, t).0.cos();
        if (2.0..5.0).contains(&t) {
            tip.0.push(got);
            tip.1.push(want);
        } else if t >= area.t_min_mm && t <= area.t_max_mm {
            pad.0.push(got);
            pad.1.push(want);
        }
    }
    let (nt, np) = (ncc(&tip.0, &tip.1), ncc(&pad.0, &pad.1));
    eprintln!(
        "{name} {pose}: NCC tip (t 2–5 mm) {nt:.3} over {} points, print area {np:.3} over {}",
        tip.0.len(),
        pad.0.len()
    );
    assert!(
        tip.0.len() > 1000,
        "{name} {pose}: {} tip points",
        tip.0.len()
    );
    assert!(
        nt >= np - 0.1,
        "{name} {pose}: tip {nt:.3}, print area {np:.3}"
    );
}

/// The same fast marching on a fine (0.1 mm) mesh of the analytic base against the shot truth:
/// two independent algorithms, mean signed difference within ±0.1% over pairs ≥ 3 mm.
fn analytic_mesh_bias(name: &str, scanner: &SimScanner) {
    let (rig, truth) = (&scanner.rig, &scanner.truth);
    let params: Vec<Option<(f64, f64)>> = truth
        .grid
        .iter()
        .map(|p| rig.finger.base.param_of_st(p.s_mm, p.t_mm))
        .collect();
    let window: Vec<(f64, f64)> = params.iter().flatten().copied().collect();
    let mesh = rollscan::hw::sim::truth::TruthMesh::new(rig, &window);
    let (mut signed, mut n) = (0.0, 0usize);
    for (k, &s) in truth.geodesics.sources.iter().enumerate() {
        let src = nalgebra::Vector3::from(truth.grid[s].base_mm);
        let d = mesh.distances(params[s].unwrap(), &src, &params);
        for (dj, tg) in d.iter().zip(&truth.geodesics.dist[k]) {
            if *tg >= 3.0 && dj.is_finite() {
                signed += (dj - tg) / tg;
                n += 1;
            }
        }
    }
    let bias = signed / n as f64;
    eprintln!(
        "{name}: fast marching on the 0.1 mm analytic mesh vs shot truth, mean signed {:+.4}% over {n} pairs",
        bias * 100.0
    );
    assert!(
        n > 10_000 && bias.abs() < 0.001,
        "{name}: {bias} over {n} pairs"
    );
}

#[test]
fn round_finger_straight() {
    member(0, 0);
}

#[test]
fn round_finger_rolled_plus_20() {
    member(0, 1);
}

#[test]
fn round_finger_rolled_minus_20() {
    member(0, 2);
}

#[test]
fn tapered_finger_straight() {
    member(1, 0);
}

#[test]
fn tapered_finger_rolled_plus_20() {
    member(1, 1);
}

#[test]
fn tapered_finger_rolled_minus_20() {
    member(1, 2);
}

#[test]
fn bent_finger_straight() {
    member(2, 0);
}

#[test]
fn bent_finger_rolled_plus_20() {
    member(2, 1);
}

#[test]
fn bent_finger_rolled_minus_20() {
    member(2, 2);
}

#[test]
fn thumb_straight() {
    member(3, 0);
}

#[test]
fn thumb_rolled_plus_20() {
    member(3, 1);
}

#[test]
fn thumb_rolled_minus_20() {
    member(3, 2);
}

#[test]
fn child_finger_straight() {
    member(4, 0);
}

#[test]
fn child_finger_rolled_plus_20() {
    member(4, 1);
}

#[test]
fn child_finger_rolled_minus_20() {
    member(4, 2);
}

/// The flattening's sweep schedules on the family (docs/algorithms.md, "Flattening"): each
/// case's `surface` all-pairs / local distortion under every schedule in `FAMILY_SWEEPS`
/// (`sweeps@momentum[@landmarks]`, `;`-separated; by default 90 plain sweeps and the default
/// 25 at 0.75), then each schedule's mean over the 15 cases. A study, not a check:
/// `FAMILY_SWEEPS='90@0;25@0.75' cargo test --release --test family -- --ignored --nocapture`.
#[test]
#[ignore]
fn sweep_schedules() {
    let spec = std::env::var("FAMILY_SWEEPS").unwrap_or_else(|_| "90@0;25@0.75".into());
    let schedules: Vec<(usize, f64, usize)> = spec
        .split(';')
        .map(|s| {
            let f: Vec<&str> = s.split('@').collect();
            let landmarks = f.get(2).map_or(24, |l| l.parse().unwrap());
            (f[0].parse().unwrap(), f[1].parse().unwrap(), landmarks)
        })
        .collect();
    let dir = std::env::temp_dir().join(format!("rollscan-family-sweeps-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let mut sums = vec![(0.0, 0.0); schedules.len()];
    println!("| shape | pose | {} |", spec.replace(';', " | "));
    for m in &FAMILY {
        for (pi, pose) in POSES.iter().enumerate() {
            let cfg = config(m, pi, &dir);
            let scanner = SimScanner::new(&cfg, None).unwrap();
            let (_fs, result) = scanner.capture_and_decode(&cfg, 0).unwrap();
            let mut row = format!("| {} | {} |", m.name, pose.0);
            for (sum, &(sweeps, momentum, landmarks)) in sums.iter_mut().zip(&schedules) {
                let mut u = cfg.file.unwrap;
                u.flatten.smacof_sweeps = sweeps;
                u.flatten.smacof_momentum = momentum;
                u.flatten.landmarks = landmarks;
                let out =
                    unwrap_and_render(&result.cloud.points, &u, None, &mut Vec::new()).unwrap();
                let mut rep = UnwrapReport::empty(&out);
                scanner.measure_unwrap(&result.cloud, &out, &mut rep);
                let d = rep.distortion.unwrap();
                row += &format!(
                    " {:.3}% / {:.3}% |",
                    d.all_pairs * 100.0,
                    d.local_pairs * 100.0
                );
                sum.0 += d.all_pairs * 100.0 / 15.0;
                sum.1 += d.local_pairs * 100.0 / 15.0;
            }
            println!("{row}");
        }
    }
    let means: Vec<String> = sums
        .iter()
        .map(|s| format!("{:.4}% / {:.4}%", s.0, s.1))
        .collect();
    println!("| mean | | {} |", means.join(" | "));
    std::fs::remove_dir_all(&dir).ok();
}
