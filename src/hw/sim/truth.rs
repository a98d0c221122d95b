//! Ground truth of a simulated finger that does not depend on any camera: the 2D print drawn from
//! φ over the rolled domain, its minutiae, and the distortion grid with its 3D points.
//!
//! The print follows the output convention (DESIGN.md): 8-bit, ridges dark (`255·(1 − cos φ)/2`),
//! fingertip up (t grows downward), and mirrored like an ink impression: +s (toward +X, which a
//! camera facing the pad sees on its right) is on the print's left. Pixel (col, row) has its centre
//! at `s = s_half − (col + ½)/ppmm`, `t = t_min + (row + ½)/ppmm`. Points off the finger are white.

use super::SimRig;
use super::ridges::Minutia;
use serde::{Deserialize, Serialize};

/// Pixels per millimetre for a resolution in pixels per inch.
pub fn ppmm(ppi: f64) -> f64 {
    ppi / 25.4
}

/// The truth print raster.
#[derive(Clone, Debug)]
pub struct TruthPrint {
    pub width: u32,
    pub height: u32,
    pub ppi: f64,
    pub gray: Vec<u8>,
}

/// A point of the distortion grid.
#[derive(Clone, Copy, Debug, Serialize, Deserialize)]
pub struct GridPoint {
    pub s_mm: f64,
    pub t_mm: f64,
    /// On the base surface (ridges removed), world mm.
    pub base_mm: [f64; 3],
    /// On the ridged surface, world mm.
    pub surface_mm: [f64; 3],
}

/// The minutiae file's content.
#[derive(Clone, Debug, Serialize)]
pub struct MinutiaeTruth<'a> {
    pub pattern: super::ridges::PatternClass,
    pub ridge_period_mm: f64,
    pub core_st_mm: [f64; 2],
    pub print_ppi: f64,
    /// Where each minutia is in the truth print, pixels (col, row).
    pub minutiae: Vec<MinutiaOut<'a>>,
}

#[derive(Clone, Debug, Serialize)]
pub struct MinutiaOut<'a> {
    #[serde(flatten)]
    pub minutia: &'a Minutia,
    pub print_px: [f64; 2],
}

impl SimRig {
    /// (s, t) → truth print pixel coordinates (col, row), continuous.
    pub fn st_to_print(&self, s: f64, t: f64) -> [f64; 2] {
        let p = &self.params.print;
        let k = ppmm(p.ppi);
        [(p.s_half_mm - s) * k - 0.5, (t - p.t_min_mm) * k - 0.5]
    }

    pub fn truth_print(&self) -> TruthPrint {
        use rayon::prelude::*;
        let p = &self.params.print;
        let k = ppmm(p.ppi);
        let width = (2.0 * p.s_half_mm * k).round() as u32;
        let height = ((p.t_max_mm - p.t_min_mm) * k).round() as u32;
        let gray = (0..width as usize * height as usize)
            .into_par_iter()
            .map(|i| {
                let (col, row) = ((i % width as usize) as f64, (i / width as usize) as f64);
                let s = p.s_half_mm - (col + 0.5) / k;
                let t = p.t_min_mm + (row + 0.5) / k;
                if self.finger.base.param_of_st(s, t).is_none() {
                    return 255;
                }
                let phi = self.finger.ridges.phase(s, t).0;
                (127.5 * (1.0 - phi.cos())).round() as u8
            })
            .collect();
        TruthPrint {
            width,
            height,
            ppi: p.ppi,
            gray,
        }
    }

    pub fn minutiae(&self) -> MinutiaeTruth<'_> {
        let r = &self.finger.ridges;
        MinutiaeTruth {
            pattern: r.class,
            ridge_period_mm: r.period_mm,
            core_st_mm: r.core_mm,
            print_ppi: self.params.print.ppi,
            minutiae: r
                .minutiae
                .iter()
                .map(|m| MinutiaOut {
                    minutia: m,
                    print_px: self.st_to_print(m.s_mm, m.t_mm),
                })
                .collect(),
        }
    }

    /// The `grid_points × grid_points` grid spanning the print area, row by row from the tip.
    /// Points off the finger, or past its sides (nail edge to nail edge), are left out.
    pub fn grid(&self) -> Vec<GridPoint> {
        let p = &self.params.print;
        let n = p.grid_points;
        let mut out = Vec::with_capacity(n * n);
        for j in 0..n {
            let t = p.t_min_mm + (p.t_max_mm - p.t_min_mm) * j as f64 / (n - 1) as f64;
            for i in 0..n {
                let s = -p.s_half_mm + 2.0 * p.s_half_mm * i as f64 / (n - 1) as f64;
                // The rolled-print area ends at the nail edges: points past the finger's sides
                // (base normal turned away from the pad) are not on a rolled print.
                let pad_side = self
                    .finger
                    .base
                    .param_of_st(s, t)
                    .is_some_and(|(th, q)| self.finger.base.sample(th, q).normal.z >= 0.0);
                if !pad_side {
                    continue;
                }
                if let Some((surface, base)) = self.finger.surface_point_st(s, t) {
                    out.push(GridPoint {
                        s_mm: s,
                        t_mm: t,
                        base_mm: base.into(),
                        surface_mm: surface.into(),
                    });
                }
            }
        }
        out
    }
}

/// Base-surface geodesic distances between grid points, shot on the analytic base surface (ridges
/// removed; [`super::shooting`]), independent of the unwrap code's mesh, solver and flattening.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct GeodesicTruth {
    /// Indices (into the grid) of the source points.
    pub sources: Vec<usize>,
    /// `dist[k][j]`: geodesic distance from `sources[k]` to grid point j, mm (JSON null: none).
    #[serde(deserialize_with = "nan_as_null::rows")]
    pub dist: Vec<Vec<f64>>,
    /// Arc-length step of the shot geodesics, mm.
    pub spacing_mm: f64,
    /// The truth's own error: mean relative error against closed-form geodesics for pairs on
    /// the developable body (unrolled straight lines), and how many pairs that used.
    #[serde(deserialize_with = "nan_as_null::value")]
    pub self_check_error: f64,
    pub self_check_pairs: usize,
}

/// A fine (θ, q) mesh of the analytic base surface covering given rolled-domain points, on which
/// the unwrap's own solver can be measured against the shot truth (its bias).
pub struct TruthMesh {
    mesh: crate::algo::mesh::TriMesh,
    nu: usize,
    nv: usize,
    th0: f64,
    q0: f64,
    dth: f64,
    dq: f64,
}

impl TruthMesh {
    /// Spacing 0.1 mm, covering the (θ, q) range of `params` with a margin.
    pub fn new(rig: &SimRig, params: &[(f64, f64)]) -> TruthMesh {
        let base = &rig.finger.base;
        let (mut th_max, mut q_lo, mut q_hi) = (0f64, f64::INFINITY, f64::NEG_INFINITY);
        for &(th, q) in params {
            th_max = th_max.max(th.abs());
            q_lo = q_lo.min(q);
            q_hi = q_hi.max(q);
        }
        let spacing = 0.1;
        let (th0, th1) = (-(th_max + 0.1), th_max + 0.1);
        let (q0, q1) = (q_lo - 1.0, (q_hi + 1.0).min(base.q_max() - 0.05));
        let nu = ((th1 - th0) * base.shape.a / spacing).ceil() as usize + 1;
        let nv = ((q1 - q0) / spacing).ceil() as usize + 1;
        let (dth, dq) = ((th1 - th0) / (nu - 1) as f64, (q1 - q0) / (nv - 1) as f64);
        let verts: Vec<[f64; 3]> = (0..nu * nv)
            .map(|k| {
                let (th, q) = (th0 + (k % nu) as f64 * dth, q0 + (k / nu) as f64 * dq);
                rig.finger.to_world(&base.sample(th, q).point).into()
            })
            .collect();
        TruthMesh {
            mesh: crate::algo::mesh::TriMesh::grid(nu, nv, verts),
            nu,
            nv,
            th0,
            q0,
            dth,
            dq,
        }
    }

    fn cell(&self, th: f64, q: f64) -> (f64, f64) {
        ((th - self.th0) / self.dth, (q - self.q0) / self.dq)
    }

    /// Geodesic distances from the base point `src` at (θ, q) to each target (θ, q).
    pub fn distances(
        &self,
        src: (f64, f64),
        src_world: &nalgebra::Vector3<f64>,
        targets: &[Option<(f64, f64)>],
    ) -> Vec<f64> {
        let (u, w) = self.cell(src.0, src.1);
        let (i, j) = ((u as usize).min(self.nu - 2), (w as usize).min(self.nv - 2));
        let nu = self.nu;
        let seeds = [
            j * nu + i,
            j * nu + i + 1,
            (j + 1) * nu + i,
            (j + 1) * nu + i + 1,
        ]
        .map(|v| v as u32);
        let mut fm = crate::algo::geodesic::FastMarching::new(&self.mesh);
        let d = fm.distances_from_point(src_world, &seeds).to_vec();
        targets
            .iter()
            .map(|t| match t {
                Some((th, q)) => {
                    crate::algo::base::bilinear(&d, self.nu, self.nv, self.cell(*th, *q))
                }
                None => f64::NAN,
            })
            .collect()
    }
}

/// One row of the minutiae-pair table (thesis table 4.1).
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct MinutiaPair {
    pub a: usize,
    pub b: usize,
    /// The minutiae's base-surface points, world mm.
    pub a_base_mm: [f64; 3],
    pub b_base_mm: [f64; 3],
    /// Between the two minutiae's base points, mm.
    pub euclidean_3d_mm: f64,
    pub geodesic_mm: f64,
    /// In the print (filled by the caller), mm (JSON null until then).
    #[serde(deserialize_with = "nan_as_null::value")]
    pub print_mm: f64,
}

impl SimRig {
    /// The geodesic shooter over the (θ, q) window of `params` with a margin.
    fn shooter(&self, params: &[Option<(f64, f64)>]) -> super::shooting::Geodesics {
        let (mut t0, mut t1, mut q0, mut q1) = (
            f64::INFINITY,
            f64::NEG_INFINITY,
            f64::INFINITY,
            f64::NEG_INFINITY,
        );
        for &(t, q) in params.iter().flatten() {
            t0 = t0.min(t);
            t1 = t1.max(t);
            q0 = q0.min(q);
            q1 = q1.max(q);
        }
        super::shooting::Geodesics::new(
            &self.finger.base.shape,
            (t0 - 0.6, t1 + 0.6),
            (q0 - 3.0, q1 + 3.0),
        )
    }

    /// Four minutiae pairs like the thesis's table 4.1: the four minutiae nearest the core, each
    /// with its nearest other minutia, with their 3D and geodesic distances.
    pub fn minutiae_pairs(&self) -> Vec<MinutiaPair> {
        use rayon::prelude::*;
        let m = &self.finger.ridges.minutiae;
        let core = self.finger.ridges.core_mm;
        let d2 = |a: usize, b: usize| (m[a].s_mm - m[b].s_mm).hypot(m[a].t_mm - m[b].t_mm);
        let mut order: Vec<usize> = (0..m.len()).collect();
        order.sort_by(|&a, &b| {
            let da = (m[a].s_mm - core[0]).hypot(m[a].t_mm - core[1]);
            let db = (m[b].s_mm - core[0]).hypot(m[b].t_mm - core[1]);
            da.total_cmp(&db)
        });
        let mut pairs: Vec<(usize, usize)> = Vec::new();
        for &a in order.iter().take(4) {
            if let Some(b) = (0..m.len())
                .filter(|&b| b != a)
                .min_by(|&x, &y| d2(a, x).total_cmp(&d2(a, y)))
            {
                pairs.push((a, b));
            }
        }
        let params: Vec<Option<(f64, f64)>> = m
            .iter()
            .map(|x| self.finger.base.param_of_st(x.s_mm, x.t_mm))
            .collect();
        let shooter = self.shooter(&params);
        let base_point = |k: usize| {
            self.finger
                .surface_point_st(m[k].s_mm, m[k].t_mm)
                .map(|(_, b)| b)
        };
        pairs
            .par_iter()
            .filter_map(|&(a, b)| {
                let (pa, pb) = (base_point(a)?, base_point(b)?);
                let g =
                    shooter.distances(params[a]?, &[params[b]], 2.0 * (pa - pb).norm() + 1.0)[0];
                Some(MinutiaPair {
                    a,
                    b,
                    a_base_mm: pa.into(),
                    b_base_mm: pb.into(),
                    euclidean_3d_mm: (pa - pb).norm(),
                    geodesic_mm: g,
                    print_mm: f64::NAN,
                })
            })
            .collect()
    }

    /// Geodesics from every `stride`-th grid point (in both directions) to all grid points.
    pub fn geodesic_truth(&self, grid: &[GridPoint], stride: usize) -> GeodesicTruth {
        use rayon::prelude::*;
        let base = &self.finger.base;
        let pr = &self.params.print;
        let params: Vec<Option<(f64, f64)>> = grid
            .iter()
            .map(|g| base.param_of_st(g.s_mm, g.t_mm))
            .collect();
        let shooter = self.shooter(&params);
        let n = pr.grid_points;
        let pick: Vec<usize> = (0..n).filter(|i| i % stride == 0 || *i == n - 1).collect();
        let sources: Vec<usize> = (0..grid.len())
            .filter(|&k| {
                let (i, j) = (
                    ((grid[k].s_mm + pr.s_half_mm) / (2.0 * pr.s_half_mm) * (n - 1) as f64).round()
                        as usize,
                    ((grid[k].t_mm - pr.t_min_mm) / (pr.t_max_mm - pr.t_min_mm) * (n - 1) as f64)
                        .round() as usize,
                );
                pick.contains(&i) && pick.contains(&j) && params[k].is_some()
            })
            .collect();
        // Geodesics are at most ~π/2 times the chord on a finger; the bound only limits how far
        // the rays run.
        let reach = |k: usize| {
            let p = nalgebra::Vector3::from(grid[k].base_mm);
            grid.iter()
                .map(|g| (nalgebra::Vector3::from(g.base_mm) - p).norm())
                .fold(0.0, f64::max)
                * 1.6
                + 1.0
        };
        let dist: Vec<Vec<f64>> = sources
            .par_iter()
            .map(|&k| {
                let mut d = shooter.distances(params[k].unwrap(), &params, reach(k));
                d[k] = 0.0;
                d
            })
            .collect();
        // Self-check against closed forms where the body is a straight generalised cylinder
        // (no taper, no bend): there geodesics unroll to straight lines in (s, t).
        let body = base.cap_arc_mm() + 3.0;
        let (mut err, mut cnt) = (0.0, 0usize);
        let straight = base.shape.taper == 0.0 && base.shape.bend_deg == 0.0;
        for (k, &s) in sources.iter().enumerate().filter(|_| straight) {
            if grid[s].t_mm < body {
                continue;
            }
            for (j, g) in grid.iter().enumerate() {
                if j == s || g.t_mm < body {
                    continue;
                }
                let exact = (g.s_mm - grid[s].s_mm).hypot(g.t_mm - grid[s].t_mm);
                if exact > 1.0 && dist[k][j].is_finite() {
                    err += (dist[k][j] - exact).abs() / exact;
                    cnt += 1;
                }
            }
        }
        GeodesicTruth {
            sources,
            dist,
            spacing_mm: super::shooting::STEP_MM,
            self_check_error: if cnt > 0 { err / cnt as f64 } else { f64::NAN },
            self_check_pairs: cnt,
        }
    }
}

/// Everything the unwrap metrics need from the simulator, recorded with simulated frame sets
/// (`truth/unwrap.json`) so a replay reports the same metrics as the live scan.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct UnwrapTruth {
    /// The print area: s ∈ ±s_half_mm, t ∈ [t_min_mm, t_max_mm].
    pub s_half_mm: f64,
    pub t_min_mm: f64,
    pub t_max_mm: f64,
    pub grid: Vec<GridPoint>,
    pub geodesics: GeodesicTruth,
    pub minutiae_pairs: Vec<MinutiaPair>,
}

impl SimRig {
    /// Every 8th grid point (both directions) is a geodesic source: 49 × 2,209 pairs.
    pub fn unwrap_truth(&self) -> UnwrapTruth {
        let grid = self.grid();
        let geodesics = self.geodesic_truth(&grid, 8);
        let p = &self.params.print;
        UnwrapTruth {
            s_half_mm: p.s_half_mm,
            t_min_mm: p.t_min_mm,
            t_max_mm: p.t_max_mm,
            grid,
            geodesics,
            minutiae_pairs: self.minutiae_pairs(),
        }
    }
}

/// serde_json writes NaN as null; these read it back as NaN.
mod nan_as_null {
    use serde::{Deserialize, Deserializer};

    pub fn value<'de, D: Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
        Ok(Option::<f64>::deserialize(d)?.unwrap_or(f64::NAN))
    }

    pub fn rows<'de, D: Deserializer<'de>>(d: D) -> Result<Vec<Vec<f64>>, D::Error> {
        let rows = Vec::<Vec<Option<f64>>>::deserialize(d)?;
        Ok(rows
            .into_iter()
            .map(|r| r.into_iter().map(|v| v.unwrap_or(f64::NAN)).collect())
            .collect())
    }
}
