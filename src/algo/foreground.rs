//! The print's foreground: which pixels of print.png are finger, as an AFIS expects it — one
//! region, a smooth boundary, no holes.
//!
//! The rasterised unwrap covers the print unevenly: cells the scan did not reach leave holes
//! (1.5–2.2% of the pixels inside a print were plain white), and the border is ragged at cell
//! scale, which a minutiae detector reads as ridge endings. The foreground is the covered
//! indicator smoothed by a Gaussian of σ = `smooth_px` and thresholded at ½ (a morphological
//! open-and-close with a soft disk, which rounds the boundary to curvature ≲ 1/σ), its largest
//! 4-connected region, with every hole (background not reachable from the image border) filled.

use super::order_growth::neighbours;
use rayon::prelude::*;
use std::collections::VecDeque;

/// The foreground mask of a `w × h` raster from the pixels `covered`.
pub fn print_foreground(covered: &[bool], w: usize, h: usize, smooth_px: f64) -> Vec<bool> {
    let ones = vec![1.0; covered.len()];
    let c: Vec<f64> = covered.iter().map(|&b| b as u8 as f64).collect();
    let s = super::base::normalised_smooth(&c, &ones, w, h, smooth_px.max(0.5), 0.0);
    let mut mask: Vec<bool> = s.par_iter().map(|v| *v >= 0.5).collect();
    keep_largest_region(&mut mask, w, h);
    fill_holes(&mut mask, w, h);
    mask
}

/// Keeps the largest 4-connected region of `true` pixels.
fn keep_largest_region(mask: &mut [bool], w: usize, h: usize) {
    let mut label = vec![0u32; mask.len()];
    let (mut best, mut best_size, mut next) = (0u32, 0usize, 1u32);
    let mut queue = VecDeque::new();
    for start in 0..mask.len() {
        if !mask[start] || label[start] != 0 {
            continue;
        }
        let mut size = 0;
        label[start] = next;
        queue.push_back(start);
        while let Some(i) = queue.pop_front() {
            size += 1;
            for j in neighbours(i, w, h) {
                if mask[j] && label[j] == 0 {
                    label[j] = next;
                    queue.push_back(j);
                }
            }
        }
        if size > best_size {
            (best, best_size) = (next, size);
        }
        next += 1;
    }
    for (m, l) in mask.iter_mut().zip(&label) {
        *m = *m && *l == best;
    }
}

/// Sets every background pixel not 4-connected to the image border.
fn fill_holes(mask: &mut [bool], w: usize, h: usize) {
    let mut outside = vec![false; mask.len()];
    let mut queue = VecDeque::new();
    for i in 0..mask.len() {
        let (r, c) = (i / w, i % w);
        if (r == 0 || c == 0 || r + 1 == h || c + 1 == w) && !mask[i] {
            outside[i] = true;
            queue.push_back(i);
        }
    }
    while let Some(i) = queue.pop_front() {
        for j in neighbours(i, w, h) {
            if !mask[j] && !outside[j] {
                outside[j] = true;
                queue.push_back(j);
            }
        }
    }
    for (m, o) in mask.iter_mut().zip(&outside) {
        *m = !*o;
    }
}

/// Fills `values` (NaN where unknown) at the `mask` pixels that have none, by normalised
/// Gaussian smoothing of the known ones at doubling widths from `sigma_px`, so a hole takes the
/// local mean level of its surroundings.
pub fn fill_in(values: &mut [f64], mask: &[bool], w: usize, h: usize, sigma_px: f64) {
    let mut sigma = sigma_px.max(1.0);
    for _ in 0..8 {
        if !values.iter().zip(mask).any(|(v, m)| *m && !v.is_finite()) {
            return;
        }
        let known: Vec<f64> = values.iter().map(|v| v.is_finite() as u8 as f64).collect();
        let vals: Vec<f64> = values
            .iter()
            .map(|v| if v.is_finite() { *v } else { 0.0 })
            .collect();
        let s = super::base::normalised_smooth(&vals, &known, w, h, sigma, 1e-6);
        for ((v, m), f) in values.iter_mut().zip(mask).zip(&s) {
            if *m && !v.is_finite() && f.is_finite() {
                *v = *f;
            }
        }
        sigma *= 2.0;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A disk with pepper holes, a ragged rim and a stray island: one smooth region, no holes.
    #[test]
    fn holes_filled_rim_smoothed_islands_dropped() {
        let (w, h) = (120usize, 100usize);
        let covered: Vec<bool> = (0..w * h)
            .map(|i| {
                let (x, y) = ((i % w) as f64 - 60.0, (i / w) as f64 - 50.0);
                let r = (x * x + y * y).sqrt();
                let ragged = 35.0 + 2.0 * ((x * 7.0).sin() + (y * 5.0).cos());
                let hole = (i * 2_654_435_761) % 97 == 0 || (x - 5.0).hypot(y) < 4.0;
                let island = (x - 55.0).abs() < 2.0 && (y - 45.0).abs() < 2.0;
                (r < ragged && !hole) || island
            })
            .collect();
        let m = print_foreground(&covered, w, h, 2.0);
        for (i, &fg) in m.iter().enumerate() {
            let (x, y) = ((i % w) as f64 - 60.0, (i / w) as f64 - 50.0);
            let r = (x * x + y * y).sqrt();
            if r < 30.0 {
                assert!(fg, "hole left at ({x}, {y})");
            }
            if r > 40.0 {
                assert!(!fg, "island or rim kept at ({x}, {y})");
            }
        }
    }

    #[test]
    fn fill_in_takes_the_surrounding_level() {
        let (w, h) = (20usize, 20usize);
        let mut v: Vec<f64> = (0..w * h)
            .map(|i| {
                if (i % w).abs_diff(10) < 3 && (i / w).abs_diff(10) < 3 {
                    f64::NAN
                } else {
                    7.0
                }
            })
            .collect();
        fill_in(&mut v, &vec![true; w * h], w, h, 1.0);
        assert!(v.iter().all(|x| (x - 7.0).abs() < 1e-9), "{v:?}");
    }
}
