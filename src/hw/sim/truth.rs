//! Ground truth of a simulated finger that does not depend on any camera: the 2D print drawn from
//! φ over the rolled domain, its minutiae, and the distortion grid with its 3D points.
//!
//! The print follows the output convention (DESIGN.md): 8-bit, ridges dark (`255·(1 − cos φ)/2`),
//! fingertip up (t grows downward), and mirrored like an ink impression: +s (toward +X, which a
//! camera facing the pad sees on its right) is on the print's left. Pixel (col, row) has its centre
//! at `s = s_half − (col + ½)/ppmm`, `t = t_min + (row + ½)/ppmm`. Points off the finger are white.

use super::SimRig;
use super::ridges::Minutia;
use serde::Serialize;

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
#[derive(Clone, Copy, Debug, Serialize)]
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
    /// Points off the finger are left out.
    pub fn grid(&self) -> Vec<GridPoint> {
        let p = &self.params.print;
        let n = p.grid_points;
        let mut out = Vec::with_capacity(n * n);
        for j in 0..n {
            let t = p.t_min_mm + (p.t_max_mm - p.t_min_mm) * j as f64 / (n - 1) as f64;
            for i in 0..n {
                let s = -p.s_half_mm + 2.0 * p.s_half_mm * i as f64 / (n - 1) as f64;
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
