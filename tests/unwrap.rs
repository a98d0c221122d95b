//! Unwrapping the default synthetic finger against ground truth (issue: unwrap stages).
//!
//! The cloud is the default rig's merged scan at stride 2 (~180,000 points, the thesis's scan
//! size); the truth is the simulator's: base-surface geodesics from a fine analytic mesh, each
//! point's true (s, t), and the ridge phase φ.

use rollscan::algo::metrics::{grid_distortion, ncc};
use rollscan::algo::unwrap::{Method, UnwrapParams, render_print, unwrap_cloud};
use rollscan::config::Config;
use rollscan::hw::sim::SimRig;
use rollscan::pipeline::{Prepared, process};

/// The default rig, its finger and its scan merged at stride 2 (~180,000 points).
fn scanned_finger() -> (Config, SimRig, rollscan::types::PointCloud) {
    scanned(Config::load(None).unwrap())
}

/// One capture of the rig `cfg` describes, decoded and merged at stride 2.
fn scanned(cfg: Config) -> (Config, SimRig, rollscan::types::PointCloud) {
    let rig = SimRig::new(&cfg.file.sim, &cfg.file.patterns).unwrap();
    let fs = rig.capture(0);
    let prepared = Prepared::new(&fs.calibration, fs.schedule.orientation);
    let mut params = cfg.process_params();
    params.merge.stride = 2;
    let cloud = process(&fs, &prepared, &params).unwrap().cloud;
    (cfg, rig, cloud)
}

#[test]
fn unwraps_meet_their_targets_and_keep_handedness() {
    let (cfg, rig, cloud) = scanned_finger();
    let grid = rig.grid();
    assert_eq!(grid.len(), 47 * 47, "the whole grid lies on the finger");
    let truth = rig.geodesic_truth(&grid, 8);
    // The truth's own error, against closed-form geodesics on the developable body (measured
    // 3.7e-6).
    assert!(
        truth.self_check_error < 1e-4,
        "truth geodesics off by {}",
        truth.self_check_error
    );
    let pos3d: Vec<[f64; 3]> = grid.iter().map(|g| g.base_mm).collect();
    let print_area = &cfg.file.sim.print;
    let mut all = Vec::new();
    for method in [Method::Surface, Method::Hull, Method::Cylinder] {
        let un = unwrap_cloud(
            &cloud.points,
            &UnwrapParams {
                method,
                ..Default::default()
            },
        )
        .unwrap();
        let uw: Vec<[f64; 2]> = grid
            .iter()
            .map(|g| un.map_world(&nalgebra::Vector3::from(g.base_mm)))
            .collect();
        let d = grid_distortion(&truth.sources, &truth.dist, &pos3d, &uw);
        assert_eq!(d.unmapped_points, 0, "{method:?}: {d:?}");
        // Print fidelity: the truth print carried through the known correspondence (each
        // point's true (s, t) and its print position) against print.png's signal.
        let print = render_print(&un, 500.0).unwrap();
        let origin = cloud.origin.as_ref().unwrap();
        let (mut got, mut want, mut mirrored, mut tile) = (vec![], vec![], vec![], vec![]);
        for (k, o) in origin.iter().enumerate() {
            let st = rig.casts[o.0 as usize].st[o.1 as usize];
            let (s, t) = (st[0] as f64, st[1] as f64);
            if s.abs() > print_area.s_half_mm || t < print_area.t_min_mm || t > print_area.t_max_mm
            {
                continue;
            }
            got.push(print.sample(un.point_uw[k][0] as f64, un.point_uw[k][1] as f64));
            want.push(rig.finger.ridges.phase(s, t).0.cos());
            mirrored.push(rig.finger.ridges.phase(-s, t).0.cos());
            tile.push((
                ((s + print_area.s_half_mm) / 5.0) as usize,
                ((t - print_area.t_min_mm) / 5.0) as usize,
            ));
        }
        let (n, nm) = (ncc(&got, &want), ncc(&got, &mirrored));
        let figures = format!("{method:?}: {d:#?}\nNCC {n:.3}, mirrored {nm:.3}");
        eprintln!("{figures}");
        assert!(n >= 0.7, "{figures}");
        assert!(nm < 0.3, "the mirrored truth matches too: {figures}");
        let mut tiles: Vec<(usize, usize)> = tile.clone();
        tiles.sort();
        tiles.dedup();
        for tk in tiles {
            let idx: Vec<usize> = (0..tile.len()).filter(|&i| tile[i] == tk).collect();
            if idx.len() < 500 {
                continue; // a sliver at the area's edge
            }
            let a: Vec<f64> = idx.iter().map(|&i| got[i]).collect();
            let b: Vec<f64> = idx.iter().map(|&i| want[i]).collect();
            let t = ncc(&a, &b);
            assert!(t >= 0.5, "5 mm tile {tk:?}: NCC {t:.3}\n{figures}");
        }
        all.push((method, d));
    }
    let (surface, hull, cylinder) = (&all[0].1, &all[1].1, &all[2].1);
    // Measured 0.55% / 0.87% (1.07% / 1.58% before the point-source fast marching and the rim
    // handling); the shot truth's own error is ~1e-5.
    assert!(
        surface.all_pairs <= 0.008 && surface.local_pairs <= 0.012,
        "surface: {surface:#?}"
    );
    assert!((surface.scale - 1.0).abs() < 0.01, "surface: {surface:#?}");
    // The thesis's own figure for its hull method is 11.55% (its Euclidean variant).
    assert!(
        hull.all_pairs <= 0.1155 && hull.euclidean_all_pairs <= 0.1155,
        "hull: {hull:#?}"
    );
    assert!(
        surface.all_pairs < cylinder.all_pairs,
        "surface {surface:#?}\ncylinder {cylinder:#?}"
    );
    assert!(
        hull.all_pairs < cylinder.all_pairs,
        "hull {hull:#?}\ncylinder {cylinder:#?}"
    );
}

/// The ridge period measured in print.png matches the truth print's, measured the same way at the
/// same place (the spiral minutiae make the local period vary: 0.37–0.47 mm across the pad).
#[test]
fn print_ridge_period_matches_the_truth_print() {
    let (_, rig, cloud) = scanned_finger();
    let un = unwrap_cloud(&cloud.points, &UnwrapParams::default()).unwrap();
    // The points' cells the unwrap stores for the print are those of each point's own frame
    // transform (what the render computed before it kept them), bit for bit.
    let (fine, cells) = un.fine().unwrap();
    assert_eq!(cells.len(), cloud.points.len());
    let mut inside = 0;
    for (q, &cell) in cloud.points.iter().zip(cells) {
        let c = un.base.frame.to_base(&nalgebra::Vector3::new(
            q[0] as f64,
            q[1] as f64,
            q[2] as f64,
        ));
        assert_eq!(cell, fine.cell_of(c[0], c[1], &un.base), "{q:?}");
        inside += usize::from(cell != u32::MAX);
    }
    assert!(
        inside * 10 > cloud.points.len() * 9,
        "{inside} points on the grid"
    );
    let print = render_print(&un, 500.0).unwrap();
    // A resolution whose raster could not be held (10¹² pixels for this finger) is refused
    // before anything is sized by it (the config's range stops at 2000 ppi; this is the guard).
    let t0 = std::time::Instant::now();
    let e = match render_print(&un, 1e6) {
        Ok(p) => panic!("rendered {} × {}", p.width, p.height),
        Err(e) => e.to_string(),
    };
    assert!(
        e.contains("too much work") && e.contains("unwrap.ppi"),
        "{e}"
    );
    assert!(
        t0.elapsed() < std::time::Duration::from_secs(5),
        "took {:?}",
        t0.elapsed()
    );
    let tp = rig.truth_print();
    let truth = rollscan::algo::unwrap::Print {
        width: tp.width,
        height: tp.height,
        ppi: tp.ppi,
        origin_mm: [0.0, 0.0],
        gray: tp.gray.clone(),
        signal: tp.gray.iter().map(|&g| 127.5 - g as f32).collect(),
        mask: vec![true; tp.gray.len()],
    };
    let k = tp.ppi / 25.4;
    let core = rig.finger.ridges.core_mm;
    for (ds, dt) in [(-5.0, 6.0), (5.0, 6.0), (-4.0, -4.0), (4.0, 4.0)] {
        let (s, t) = (core[0] + ds, core[1] + dt);
        let (_, base) = rig.finger.surface_point_st(s, t).unwrap();
        let got = rollscan::algo::metrics::ridge_period_mm(&print, un.map_world(&base), 2.5)
            .expect("window inside the print");
        let px = rig.st_to_print(s, t);
        let want = rollscan::algo::metrics::ridge_period_mm(&truth, [px[0] / k, px[1] / k], 2.5)
            .expect("window inside the truth print");
        eprintln!("ridge period at ({s:.1}, {t:.1}): print {got:.4} mm, truth print {want:.4} mm");
        assert!(
            (got - want).abs() / want < 0.05,
            "at (s, t) = ({s:.1}, {t:.1}): print {got:.4} mm, truth print {want:.4} mm"
        );
    }
}

/// On the scanned finger (not just analytic shapes) no PCA normal points inward, and the stress
/// refinement beats plain landmark MDS on local distances.
#[test]
fn finger_normals_point_outward_and_refinement_beats_plain_mds() {
    use rollscan::algo::knn::{KnnParams, find_neighbours};
    use rollscan::algo::normals::{NormalParams, estimate_normals};
    let (cfg, rig, cloud) = scanned_finger();
    let nb = find_neighbours(&cloud.points, &KnnParams::default()).unwrap();
    let normals = estimate_normals(&cloud.points, &nb, &NormalParams::default()).unwrap();
    // Against the true base normal under each point. Inside the print area none may point
    // inward; beyond it, on the scan's ragged outer rim, a handful do (reported, not asserted).
    let area = &cfg.file.sim.print;
    let (mut inside, mut rim, mut inside_n) = (0usize, 0usize, 0usize);
    for (o, n) in cloud.origin.as_ref().unwrap().iter().zip(&normals) {
        let t = rig.casts[o.0 as usize].base_normal[o.1 as usize];
        let st = rig.casts[o.0 as usize].st[o.1 as usize];
        let in_area = (st[0] as f64).abs() <= area.s_half_mm
            && (st[1] as f64) >= area.t_min_mm
            && (st[1] as f64) <= area.t_max_mm;
        let inward = t[0] * n[0] + t[1] * n[1] + t[2] * n[2] < 0.0;
        inside_n += in_area as usize;
        match (in_area, inward) {
            (true, true) => inside += 1,
            (false, true) => rim += 1,
            _ => {}
        }
    }
    eprintln!(
        "inward normals: {inside} of {inside_n} in the print area, {rim} of {} outside it",
        normals.len() - inside_n
    );
    assert_eq!(
        inside, 0,
        "{inside} of {inside_n} normals in the print area point into the finger"
    );

    let grid = rig.grid();
    let truth = rig.geodesic_truth(&grid, 8);
    let pos3d: Vec<[f64; 3]> = grid.iter().map(|g| g.base_mm).collect();
    let local = |sweeps: usize| {
        let mut p = UnwrapParams::default();
        p.flatten.smacof_sweeps = sweeps;
        let un = unwrap_cloud(&cloud.points, &p).unwrap();
        let uw: Vec<[f64; 2]> = grid
            .iter()
            .map(|g| un.map_world(&nalgebra::Vector3::from(g.base_mm)))
            .collect();
        grid_distortion(&truth.sources, &truth.dist, &pos3d, &uw)
    };
    let (plain, refined) = (
        local(0),
        local(UnwrapParams::default().flatten.smacof_sweeps),
    );
    eprintln!("plain MDS {plain:#?}\nrefined {refined:#?}");
    assert!(
        refined.local_pairs < plain.local_pairs,
        "plain {plain:#?}\nrefined {refined:#?}"
    );
    assert!(
        refined.all_pairs < plain.all_pairs,
        "plain {plain:#?}\nrefined {refined:#?}"
    );
}

/// A developable patch sampled as a scan would be, and the exact unrolling of each sample.
struct Developable {
    points: Vec<[f32; 3]>,
    /// Unrolled plane position of each point, mm.
    plane: Vec<[f64; 2]>,
    /// Whether the straight segment between two plane positions stays on the patch (then it is
    /// the geodesic).
    inside: Box<dyn Fn([f64; 2], [f64; 2]) -> bool>,
}

/// A cylinder of radius `r` over `span` radians around its pad (+Z) and `len` mm along +Y,
/// sampled every `h` mm with a deterministic sub-cell jitter.
fn cylinder_patch(r: f64, span: f64, len: f64, h: f64) -> Developable {
    let (nu, nv) = ((r * span / h) as usize, (len / h) as usize);
    let mut out = Developable {
        points: Vec::new(),
        plane: Vec::new(),
        inside: Box::new(|_, _| true),
    };
    for j in 0..nv {
        for i in 0..nu {
            let (ju, jv) = jitter(i, j);
            let s = (i as f64 + ju) * h - 0.5 * r * span;
            let y = (j as f64 + jv) * h;
            let th = s / r;
            out.points
                .push([(r * th.sin()) as f32, y as f32, (r * th.cos()) as f32]);
            out.plane.push([s, y]);
        }
    }
    out
}

/// A cone about +Y, radius `r0` at y = 0 narrowing to `r1` at y = `len` (a tapered finger's
/// body), over `span` radians around +Z. Unrolled, it is an annular sector about the apex.
fn cone_patch(r0: f64, r1: f64, span: f64, len: f64, h: f64) -> Developable {
    let slope = (r0 - r1) / len;
    let slant = (1.0 + slope * slope).sqrt();
    // Distance from the apex along the surface, at y = 0 and y = len.
    let (rho0, rho1) = (r0 / slope * slant, r1 / slope * slant);
    let k = r0 / rho0; // unrolled angle per radian around the axis
    let (nu, nv) = ((r0 * span / h) as usize, ((rho0 - rho1) / h) as usize);
    let mut out = Developable {
        points: Vec::new(),
        plane: Vec::new(),
        inside: Box::new(move |a: [f64; 2], b: [f64; 2]| {
            // The segment's nearest approach to the apex (the plane origin) must stay outside
            // the inner arc.
            let (dx, dy) = (b[0] - a[0], b[1] - a[1]);
            let t = (-(a[0] * dx + a[1] * dy) / (dx * dx + dy * dy)).clamp(0.0, 1.0);
            (a[0] + t * dx).hypot(a[1] + t * dy) >= rho1
        }),
    };
    for j in 0..nv {
        let rho_row = rho0 - j as f64 * h;
        let ni = (nu as f64 * rho_row / rho0) as usize;
        for i in 0..ni {
            let (ju, jv) = jitter(i, j);
            let rho = rho_row - jv * h;
            let r = rho * k;
            let th = ((i as f64 + ju) / ni as f64 - 0.5) * span;
            let y = len * (rho0 - rho) / (rho0 - rho1);
            out.points
                .push([(r * th.sin()) as f32, y as f32, (r * th.cos()) as f32]);
            let phi = th * k;
            out.plane.push([rho * phi.sin(), rho * phi.cos()]);
        }
    }
    out
}

fn jitter(i: usize, j: usize) -> (f64, f64) {
    let h = (i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (j as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F);
    let h = h ^ (h >> 29);
    (
        (h & 0xffff) as f64 / 65536.0,
        ((h >> 16) & 0xffff) as f64 / 65536.0,
    )
}

/// Mean relative error of print distances against the unrolled ones over a sample of pairs at
/// least 1 mm apart whose unrolled segment stays on the patch, and the least-squares scale.
fn developable_error(p: &Developable, method: Method) -> (f64, f64, usize) {
    let un = unwrap_cloud(
        &p.points,
        &UnwrapParams {
            method,
            print_length_radii: 0.0,
            ..Default::default()
        },
    )
    .unwrap();
    let n = p.points.len();
    let sample: Vec<usize> = (0..n).step_by(n / 400).collect();
    let at = |k: usize| {
        let q = p.points[k];
        un.map_world(&nalgebra::Vector3::new(
            q[0] as f64,
            q[1] as f64,
            q[2] as f64,
        ))
    };
    let uw: Vec<[f64; 2]> = sample.iter().map(|&k| at(k)).collect();
    let (mut err, mut dg, mut gg, mut pairs) = (0.0, 0.0, 0.0, 0usize);
    for (a, &i) in sample.iter().enumerate() {
        for (b, &j) in sample.iter().enumerate().skip(a + 1) {
            let (pa, pb) = (p.plane[i], p.plane[j]);
            let g = (pa[0] - pb[0]).hypot(pa[1] - pb[1]);
            if g < 1.0 || !(p.inside)(pa, pb) || !uw[a][0].is_finite() || !uw[b][0].is_finite() {
                continue;
            }
            let d = (uw[a][0] - uw[b][0]).hypot(uw[a][1] - uw[b][1]);
            err += (d - g).abs() / g;
            dg += d * g;
            gg += g * g;
            pairs += 1;
        }
    }
    (err / pairs as f64, dg / gg, pairs)
}

/// Where the skin is developable an unwrap must be an isometry: on a cylinder patch (an
/// idealised finger body) and on a cone (a tapered one), all-pairs error ≤ 0.2% and the scale
/// within 0.1%. The cylindrical baseline is exact only on the cylinder.
#[test]
fn developable_patches_unwrap_isometrically() {
    let shapes = [
        ("cylinder", cylinder_patch(8.0, 3.5, 24.0, 0.06)),
        ("cone", cone_patch(9.0, 6.5, 3.5, 24.0, 0.06)),
    ];
    for (name, patch) in &shapes {
        for method in [Method::Surface, Method::Equidistant, Method::Cylinder] {
            let (e, scale, pairs) = developable_error(patch, method);
            eprintln!(
                "{name} ({} points), {method:?}: all pairs {:.3}%, scale {:.4} ({pairs} pairs)",
                patch.points.len(),
                e * 100.0,
                scale
            );
            if method == Method::Surface {
                assert!(pairs > 10_000, "{pairs}");
                assert!(e <= 0.002, "{name}: all pairs {e}");
                assert!((scale - 1.0).abs() <= 0.001, "{name}: scale {scale}");
            }
        }
    }
}

/// The tip renders as well as the pad: the print's correlation with the truth ridge signal over
/// the first millimetres below the apex (past the simulator's 1.5 mm ridge fade) is at least the
/// pad's minus 0.1.
#[test]
fn the_tip_renders_as_well_as_the_pad() {
    let (cfg, rig, cloud) = scanned_finger();
    let un = unwrap_cloud(&cloud.points, &UnwrapParams::default()).unwrap();
    let print = render_print(&un, 500.0).unwrap();
    let area = &cfg.file.sim.print;
    let (mut tip, mut pad) = ((vec![], vec![]), (vec![], vec![]));
    for (k, o) in cloud.origin.as_ref().unwrap().iter().enumerate() {
        let st = rig.casts[o.0 as usize].st[o.1 as usize];
        let (s, t) = (st[0] as f64, st[1] as f64);
        let got = print.sample(un.point_uw[k][0] as f64, un.point_uw[k][1] as f64);
        let want = rig.finger.ridges.phase(s, t).0.cos();
        if (2.0..5.0).contains(&t) && s.abs() <= area.s_half_mm {
            tip.0.push(got);
            tip.1.push(want);
        } else if t >= area.t_min_mm && t <= area.t_max_mm && s.abs() <= area.s_half_mm {
            pad.0.push(got);
            pad.1.push(want);
        }
    }
    let (nt, np) = (ncc(&tip.0, &tip.1), ncc(&pad.0, &pad.1));
    eprintln!(
        "NCC: tip (t 2–5 mm) {nt:.3} over {} points, pad {np:.3} over {}",
        tip.0.len(),
        pad.0.len()
    );
    assert!(tip.0.len() > 2000, "{} tip points", tip.0.len());
    assert!(nt >= np - 0.1, "tip {nt:.3}, pad {np:.3}");
}

/// A spherical cap cannot be flattened without distortion: by Milnor's theorem ("A problem in
/// cartography", 1969) every map of a cap of angular radius α has a ratio of largest to smallest
/// distance scale (over all pairs) of at least α / sin α, which the azimuthal equidistant map
/// attains. The unwrap must respect the bound (a map beating it would mean wrong truth or a
/// wrong metric). Measured: ratio 1.3955 against the bound 1.1392 (the unwrap minimises mean, not
/// worst-case, distortion), all pairs 1.77% against the azimuthal equidistant map's 2.21%.
#[test]
fn a_sphere_cap_meets_its_distortion_bound() {
    let (r, alpha) = (8.0f64, 50f64.to_radians());
    // Fibonacci lattice restricted to the cap about +Z: near-uniform, deterministic.
    let n_all = 1_200_000usize;
    let golden = std::f64::consts::PI * (3.0 - 5f64.sqrt());
    let mut points = Vec::new();
    let mut dirs = Vec::new();
    for i in 0..n_all {
        let z = 1.0 - 2.0 * (i as f64 + 0.5) / n_all as f64;
        if z < alpha.cos() {
            break;
        }
        let rho = (1.0 - z * z).sqrt();
        let (s, c) = (golden * i as f64).sin_cos();
        let d = nalgebra::Vector3::new(rho * c, rho * s, z);
        points.push([(r * d.x) as f32, (r * d.y) as f32, (r * d.z) as f32]);
        dirs.push(d);
    }
    let p = UnwrapParams {
        print_length_radii: 0.0,
        ..Default::default()
    };
    let un = unwrap_cloud(&points, &p).unwrap();
    let sample: Vec<usize> = (0..points.len()).step_by(points.len() / 300).collect();
    let uw: Vec<[f64; 2]> = sample
        .iter()
        .map(|&k| un.map_world(&(dirs[k] * r)))
        .collect();
    // The optimal map for Milnor's criterion: azimuthal equidistant about the cap's centre.
    let aeqd: Vec<[f64; 2]> = sample
        .iter()
        .map(|&k| {
            let d = dirs[k];
            let (pol, az) = (d.z.clamp(-1.0, 1.0).acos(), d.y.atan2(d.x));
            [r * pol * az.cos(), r * pol * az.sin()]
        })
        .collect();
    let measure = |uw: &[[f64; 2]]| {
        let (mut lo, mut hi, mut err, mut n) = (f64::INFINITY, 0f64, 0.0, 0usize);
        for (a, &i) in sample.iter().enumerate() {
            for (b, &j) in sample.iter().enumerate().skip(a + 1) {
                let g = r * dirs[i].dot(&dirs[j]).clamp(-1.0, 1.0).acos();
                if g < 1.0 || !uw[a][0].is_finite() || !uw[b][0].is_finite() {
                    continue;
                }
                let d = (uw[a][0] - uw[b][0]).hypot(uw[a][1] - uw[b][1]);
                lo = lo.min(d / g);
                hi = hi.max(d / g);
                err += (d - g).abs() / g;
                n += 1;
            }
        }
        (hi / lo, err / n as f64, n)
    };
    let bound = alpha / alpha.sin();
    let (ratio, err, n) = measure(&uw);
    let (ratio_aeqd, err_aeqd, _) = measure(&aeqd);
    eprintln!(
        "sphere cap α = 50° ({} points, {n} pairs): scale ratio {ratio:.4}, all pairs {:.2}%; \
         azimuthal equidistant {ratio_aeqd:.4}, {:.2}%; Milnor's bound {bound:.4}",
        points.len(),
        100.0 * err,
        100.0 * err_aeqd
    );
    assert!(n > 20_000, "{n} pairs");
    // The bound holds for both (the test's own check: the optimal map attains it).
    assert!((ratio_aeqd - bound).abs() < 0.01, "{ratio_aeqd} vs {bound}");
    assert!(
        ratio >= bound - 1e-3,
        "beats Milnor's bound: {ratio} < {bound}"
    );
    // The unwrap minimises mean (not worst-case) distortion: on that it must beat the map that is
    // optimal for the worst case.
    assert!(
        err < err_aeqd,
        "all pairs {err} vs azimuthal equidistant {err_aeqd}"
    );
}

/// The print ends at the first-joint crease: the simulated finger with a crease (a 0.12 mm
/// furrow, 1.5 mm wide, without ridges) 3 mm below the print area, on the default shape and on
/// a thumb-sized one. Of the scan's points across the print area's width, those more than 1.5 mm
/// above the crease (toward the tip) are in the print and those more than 1.5 mm below it are
/// not (≥ 99% each); the same finger without a crease has none found and its print ends at
/// `print_length_radii`, past where the crease would be.
#[test]
fn the_print_ends_at_the_first_joint_crease() {
    let shapes = [
        ("default", "", 24.0),
        (
            "thumb",
            "half_width_mm = 10.5\nhalf_thickness_mm = 8.5\ntip_length_mm = 10.0\n\
             body_length_mm = 35.0\npad_exponent = 2.8\ntip_exponent = 2.4\n",
            31.0,
        ),
    ];
    let dir = std::env::temp_dir().join(format!("rollscan-crease-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    for (name, keys, t_max) in shapes {
        for crease in [true, false] {
            let tc = t_max + 3.0;
            let text = format!(
                "[sim.finger]\n{keys}crease_t_mm = {}\n[sim.print]\nt_max_mm = {t_max}\n\
                 s_half_mm = 8.0\n",
                if crease { tc } else { 0.0 }
            );
            let path = dir.join(format!("{name}-{crease}.toml"));
            std::fs::write(&path, text).unwrap();
            let (_, rig, cloud) = scanned(Config::load(Some(&path)).unwrap());
            let un = unwrap_cloud(&cloud.points, &UnwrapParams::default()).unwrap();
            let (mut above, mut below) = ((0usize, 0usize), (0usize, 0usize));
            for (k, o) in cloud.origin.as_ref().unwrap().iter().enumerate() {
                let st = rig.casts[o.0 as usize].st[o.1 as usize];
                let (s, t) = (st[0] as f64, st[1] as f64);
                if s.abs() > 8.0 || t < 6.0 {
                    continue;
                }
                let mapped = un.point_uw[k][0].is_finite() as usize;
                if t < tc - 1.5 {
                    above = (above.0 + 1, above.1 + mapped);
                } else if t > tc + 1.5 {
                    below = (below.0 + 1, below.1 + mapped);
                }
            }
            eprintln!(
                "{name}, crease {crease} (t = {tc} mm): found {:.1?} mm from the tip; in the \
                 print {} of {} points above it, {} of {} below",
                un.crease_mm, above.1, above.0, below.1, below.0
            );
            assert!(
                above.0 > 1000 && below.0 > 1000,
                "{name}: {above:?} {below:?}"
            );
            assert!(
                above.1 * 100 >= above.0 * 99,
                "{name} {crease}: above {above:?}"
            );
            if crease {
                assert!(un.crease_mm.is_some(), "{name}: no crease found");
                assert!(
                    below.1 * 100 <= below.0,
                    "{name}: below the crease {below:?}"
                );
            } else {
                assert!(
                    un.crease_mm.is_none(),
                    "{name}: a crease found where there is none"
                );
                assert!(below.1 * 2 > below.0, "{name}: print cut short {below:?}");
            }
        }
    }
    std::fs::remove_dir_all(&dir).ok();
}

/// A scan's neighbours found on its cameras' pixel grids are the k-d tree's except along the
/// seams between cameras, and the curvature they give follows the true ridges as well as the
/// tree's does: the mean curvature's correlation with the simulator's ridge height at each point
/// (a crest of height h on a ridge of period λ bends by ≈ (2π/λ)²·h).
#[test]
fn grid_neighbours_of_a_scan_are_its_nearest_and_find_the_true_ridges() {
    grid_neighbours_against_the_tree_and_truth("ideal", scanned_finger(), 0.45);
    // Skin scattering, a sheen, room light, defocus and motion: noisier points, more holes.
    let typical = Config::parse("[sim]\npreset = \"typical\"\n", "typical.toml").unwrap();
    grid_neighbours_against_the_tree_and_truth("typical", scanned(typical), 0.15);
}

fn grid_neighbours_against_the_tree_and_truth(
    name: &str,
    (_, rig, cloud): (Config, SimRig, rollscan::types::PointCloud),
    min_ncc: f64,
) {
    use rollscan::algo::knn::{KnnParams, PixelGrid, find_neighbours, grid_neighbours};
    use rollscan::algo::unwrap::curvature_signal;
    let origin = cloud.origin.as_ref().unwrap();
    let sizes: Vec<(u32, u32)> = rig.casts.iter().map(|c| (c.width, c.height)).collect();
    let grid = PixelGrid {
        origin,
        sizes: &sizes,
    };
    let k = KnnParams::default();
    let tree = find_neighbours(&cloud.points, &k).unwrap();
    let on_grid = grid_neighbours(&cloud.points, &grid, &k).unwrap();
    let same = (0..cloud.len())
        .filter(|&i| {
            let (mut a, mut b) = (tree.of(i).to_vec(), on_grid.of(i).to_vec());
            a.sort_unstable();
            b.sort_unstable();
            a == b
        })
        .count();
    let same = same as f64 / cloud.len() as f64;
    // Ridge height at each point, and the two curvature signals' correlation with it.
    let truth: Vec<f64> = origin
        .iter()
        .map(|o| rig.casts[o.0 as usize].ridge_mm[o.1 as usize] as f64)
        .collect();
    let corr = |h: &[f32]| {
        let h: Vec<f64> = h.iter().map(|&v| v as f64).collect();
        rollscan::algo::metrics::ncc(&h, &truth)
    };
    let with_tree = corr(
        &curvature_signal(&cloud.points, &k, None)
            .unwrap()
            .mean_curvature,
    );
    let with_grid = corr(
        &curvature_signal(&cloud.points, &k, Some(&grid))
            .unwrap()
            .mean_curvature,
    );
    eprintln!(
        "{name}: {} points: {:.2}% with the k-d tree's neighbours; mean curvature vs ridge \
         height: NCC {with_tree:.4} (k-d tree), {with_grid:.4} (grid)",
        cloud.len(),
        100.0 * same
    );
    assert!(same > 0.95, "{name}: {same}");
    assert!(with_grid > min_ncc, "{name}: {with_grid}");
    assert!(
        with_grid > with_tree - 0.01,
        "{name}: {with_grid} vs {with_tree}"
    );
}
