//! The printed calibration target: a checkerboard of known pitch, and its detection in an image.
//!
//! Board frame: the inner corner (0, 0) at the origin, corner (i, j) at (i·pitch, j·pitch, 0),
//! i along the board's x (`cols` corners), j along its y (`rows` corners), z into the board: a
//! camera facing the printed side sees x and y as an image's x and y (up to rotation), never
//! mirrored. The square whose corners are (i, j) … (i + 1, j + 1) is black when i + j is even
//! (the squares of the outer ring, i or j = −1, included), so with `cols + rows` odd the corner
//! labelling is unique: a 180° turn would put a white square at (0, 0).
//!
//! Detection ([`detect`]): saddle points of the Hessian (det H < 0 at an X-junction, ~0 on an
//! edge, > 0 on a blob) at σ 1.5 px, confirmed by the four alternating arcs of an X on a circle
//! around each; the lattice grown from the most central corner by predicting each neighbour
//! from the local corner spacing, so perspective and lens distortion are followed; every one of
//! the `cols × rows` corners must be found (a partly hidden target is refused, counted); then
//! refined to sub-pixel by the gradient-orthogonality condition (OpenCV's `cornerSubPix`): the
//! image gradient at every point near a corner is orthogonal to the vector from the corner.
//! [`edge_width_px`] measures the sharpness of the board's edges (10–90% rise), for rejecting
//! blurred views.

use nalgebra::{Matrix2, Vector2};
use std::collections::HashMap;

/// Most corner candidates a view may have: the board's own at most 64 × 64, and clutter.
pub const MAX_CANDIDATES: usize = 10_000;

/// A checkerboard's inner-corner grid and its pitch.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Board {
    /// Inner corners along the board's x: [3, 64].
    pub cols: u32,
    /// Inner corners along the board's y: [3, 64]; `cols + rows` odd.
    pub rows: u32,
    /// Square side, mm: (0, 100].
    pub pitch_mm: f64,
}

/// Why a view's target was not found.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum TargetError {
    #[error("board: {0}")]
    Board(String),
    #[error("no checkerboard corner found")]
    NoCorners,
    #[error("found {found} of the board's {expected} corners (hidden, cut off or out of focus)")]
    Incomplete { found: usize, expected: usize },
    #[error("the corners found do not form the board's {cols} × {rows} grid: {why}")]
    NotAGrid { cols: u32, rows: u32, why: String },
}

impl Board {
    pub fn validate(&self) -> Result<(), TargetError> {
        if !(3..=64).contains(&self.cols) || !(3..=64).contains(&self.rows) {
            return Err(TargetError::Board(format!(
                "cols and rows must be in [3, 64], not {} × {}",
                self.cols, self.rows
            )));
        }
        if (self.cols + self.rows) % 2 == 0 {
            return Err(TargetError::Board(format!(
                "cols + rows must be odd ({} × {}): an even sum leaves the board's 180° turn \
                 ambiguous",
                self.cols, self.rows
            )));
        }
        if !(self.pitch_mm > 0.0 && self.pitch_mm <= 100.0) {
            return Err(TargetError::Board(format!(
                "pitch_mm must be in (0, 100], not {}",
                self.pitch_mm
            )));
        }
        Ok(())
    }

    /// Number of inner corners.
    pub fn len(&self) -> usize {
        (self.cols * self.rows) as usize
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Board-frame position (mm, z = 0) of corner k = j·cols + i.
    pub fn corner_mm(&self, k: usize) -> [f64; 2] {
        let (i, j) = (k % self.cols as usize, k / self.cols as usize);
        [i as f64 * self.pitch_mm, j as f64 * self.pitch_mm]
    }

    /// Albedo at board-frame (x, y) mm: black squares (0.05), white squares and a white margin
    /// of one square around the checkerboard (0.85), nothing (`None`) beyond it.
    pub fn albedo(&self, x: f64, y: f64) -> Option<f64> {
        let (a, b) = ((x / self.pitch_mm).floor(), (y / self.pitch_mm).floor());
        let (lo_a, hi_a) = (-2.0, self.cols as f64);
        let (lo_b, hi_b) = (-2.0, self.rows as f64);
        if a < lo_a || a > hi_a || b < lo_b || b > hi_b {
            return None;
        }
        // The margin: the ring of squares outside the checkerboard's (cols + 1) × (rows + 1).
        if a == lo_a || a == hi_a || b == lo_b || b == hi_b {
            return Some(0.85);
        }
        let black = (a as i64 + b as i64).rem_euclid(2) == 0;
        Some(if black { 0.05 } else { 0.85 })
    }
}

/// A gray image as f32, row-major.
pub struct Gray<'a> {
    pub width: usize,
    pub height: usize,
    pub pixels: &'a [f32],
}

fn gaussian_kernel(sigma: f64) -> Vec<f32> {
    let r = (3.0 * sigma).ceil() as isize;
    let k: Vec<f64> = (-r..=r)
        .map(|x| (-(x * x) as f64 / (2.0 * sigma * sigma)).exp())
        .collect();
    let s: f64 = k.iter().sum();
    k.iter().map(|v| (v / s) as f32).collect()
}

/// Separable Gaussian blur, edges clamped.
fn blur(img: &[f32], w: usize, h: usize, sigma: f64) -> Vec<f32> {
    use rayon::prelude::*;
    let k = gaussian_kernel(sigma);
    let r = (k.len() / 2) as isize;
    let mut tmp = vec![0f32; w * h];
    tmp.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        for (x, o) in row.iter_mut().enumerate() {
            let mut acc = 0.0;
            for (t, kv) in k.iter().enumerate() {
                let xx = (x as isize + t as isize - r).clamp(0, w as isize - 1) as usize;
                acc += kv * img[y * w + xx];
            }
            *o = acc;
        }
    });
    let mut out = vec![0f32; w * h];
    out.par_chunks_mut(w).enumerate().for_each(|(y, row)| {
        for (x, o) in row.iter_mut().enumerate() {
            let mut acc = 0.0;
            for (t, kv) in k.iter().enumerate() {
                let yy = (y as isize + t as isize - r).clamp(0, h as isize - 1) as usize;
                acc += kv * tmp[yy * w + x];
            }
            *o = acc;
        }
    });
    out
}

fn sample(img: &[f32], w: usize, h: usize, x: f64, y: f64) -> f64 {
    let (x, y) = (x.clamp(0.0, (w - 1) as f64), y.clamp(0.0, (h - 1) as f64));
    let (x0, y0) = ((x as usize).min(w - 2), (y as usize).min(h - 2));
    let (fx, fy) = (x - x0 as f64, y - y0 as f64);
    let v = |a: usize, b: usize| img[b * w + a] as f64;
    (v(x0, y0) * (1.0 - fx) + v(x0 + 1, y0) * fx) * (1.0 - fy)
        + (v(x0, y0 + 1) * (1.0 - fx) + v(x0 + 1, y0 + 1) * fx) * fy
}

/// Whether the ring of radius `r` around (x, y) shows an X: four arcs alternating about the
/// ring's mean, each at least 1/16 of the ring, opposite arcs alike, and contrast above `min`.
fn is_x(img: &[f32], w: usize, h: usize, x: f64, y: f64, r: f64, min: f64) -> bool {
    const N: usize = 48;
    let v: Vec<f64> = (0..N)
        .map(|k| {
            let a = std::f64::consts::TAU * k as f64 / N as f64;
            sample(img, w, h, x + r * a.cos(), y + r * a.sin())
        })
        .collect();
    let mean = v.iter().sum::<f64>() / N as f64;
    let (lo, hi) = v
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(l, h), &s| {
            (l.min(s), h.max(s))
        });
    if hi - lo < min {
        return false;
    }
    let sign: Vec<bool> = v.iter().map(|s| *s > mean).collect();
    let changes = (0..N).filter(|&k| sign[k] != sign[(k + 1) % N]).count();
    if changes != 4 {
        return false;
    }
    // Opposite points agree (an X is symmetric under a half turn), and each arc is not tiny.
    let agree = (0..N / 2).filter(|&k| sign[k] == sign[k + N / 2]).count();
    agree >= N / 2 - 4
}

/// Saddle-point candidates: local minima of det H below a fraction of the strongest, that pass
/// the X test.
fn candidates(img: &Gray) -> (Vec<[f64; 2]>, Vec<f32>) {
    let (w, h) = (img.width, img.height);
    let s = blur(img.pixels, w, h, 1.5);
    let at = |x: usize, y: usize| s[y * w + x];
    let mut det = vec![0f32; w * h];
    for y in 1..h - 1 {
        for x in 1..w - 1 {
            let ixx = at(x + 1, y) - 2.0 * at(x, y) + at(x - 1, y);
            let iyy = at(x, y + 1) - 2.0 * at(x, y) + at(x, y - 1);
            let ixy =
                0.25 * (at(x + 1, y + 1) - at(x - 1, y + 1) - at(x + 1, y - 1) + at(x - 1, y - 1));
            det[y * w + x] = ixx * iyy - ixy * ixy;
        }
    }
    let strongest = det.iter().fold(0f32, |m, &d| m.min(d));
    let threshold = 0.05 * strongest;
    let (lo, hi) = img
        .pixels
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(l, h), &v| {
            (l.min(v), h.max(v))
        });
    let min_contrast = 0.25 * (hi - lo) as f64;
    let nms = 4usize;
    let mut out = Vec::new();
    for y in nms.max(6)..h.saturating_sub(nms.max(6)) {
        for x in nms.max(6)..w.saturating_sub(nms.max(6)) {
            let d = det[y * w + x];
            if d >= threshold {
                continue;
            }
            let mut is_min = true;
            'n: for yy in y - nms..=y + nms {
                for xx in x - nms..=x + nms {
                    let o = det[yy * w + xx];
                    if o < d || (o == d && (yy * w + xx) < (y * w + x)) {
                        is_min = false;
                        break 'n;
                    }
                }
            }
            if is_min && is_x(&s, w, h, x as f64, y as f64, 5.0, min_contrast) {
                out.push([x as f64, y as f64]);
            }
        }
    }
    (out, s)
}

/// Refines a corner to sub-pixel: Σ g gᵀ (q − p) = 0 over a window of radius `r` (gradients
/// of the lightly smoothed image, weighted by a Gaussian), iterated.
fn refine(s: &[f32], w: usize, h: usize, p: [f64; 2], r: usize) -> Option<[f64; 2]> {
    let mut q = Vector2::new(p[0], p[1]);
    for _ in 0..10 {
        let (mut a, mut b) = (Matrix2::zeros(), Vector2::zeros());
        let ri = r as isize;
        for dy in -ri..=ri {
            for dx in -ri..=ri {
                let (x, y) = (q.x + dx as f64, q.y + dy as f64);
                if x < 1.0 || y < 1.0 || x > (w - 2) as f64 || y > (h - 2) as f64 {
                    return None;
                }
                let gx = 0.5 * (sample(s, w, h, x + 1.0, y) - sample(s, w, h, x - 1.0, y));
                let gy = 0.5 * (sample(s, w, h, x, y + 1.0) - sample(s, w, h, x, y - 1.0));
                let wt = (-((dx * dx + dy * dy) as f64) / (2.0 * (0.5 * r as f64).powi(2))).exp();
                let g = Vector2::new(gx, gy);
                let gg = g * g.transpose() * wt;
                a += gg;
                b += gg * Vector2::new(x, y);
            }
        }
        let next = a.try_inverse()? * b;
        let step = (next - q).norm();
        q = next;
        if step > r as f64 {
            return None;
        }
        if step < 1e-4 {
            break;
        }
    }
    Some([q.x, q.y])
}

/// Detects the board: its `cols × rows` corners in pixels, ordered k = j·cols + i (see the
/// module doc), or why not.
pub fn detect(img: &Gray, board: &Board) -> Result<Vec<[f64; 2]>, TargetError> {
    board.validate()?;
    if img.width < 16 || img.height < 16 {
        return Err(TargetError::NoCorners);
    }
    let (cands, s) = candidates(img);
    if cands.is_empty() {
        return Err(TargetError::NoCorners);
    }
    let expected = board.len();
    // The lattice search is quadratic in the candidates: an image of X-like clutter (a
    // textured background, noise) is refused before it, not searched for seconds.
    if cands.len() > MAX_CANDIDATES {
        return Err(TargetError::NotAGrid {
            cols: board.cols,
            rows: board.rows,
            why: format!(
                "{} corner-like points, more than {MAX_CANDIDATES} (a cluttered or noisy image)",
                cands.len()
            ),
        });
    }
    // Grow the lattice from the candidate nearest the candidates' centroid.
    let n = cands.len();
    let (mx, my) = cands.iter().fold((0.0, 0.0), |(a, b), c| {
        (a + c[0] / n as f64, b + c[1] / n as f64)
    });
    let dist = |a: [f64; 2], b: [f64; 2]| (a[0] - b[0]).hypot(a[1] - b[1]);
    let seed = (0..n)
        .min_by(|&a, &b| dist(cands[a], [mx, my]).total_cmp(&dist(cands[b], [mx, my])))
        .unwrap();
    let mut near: Vec<usize> = (0..n).filter(|&k| k != seed).collect();
    near.sort_by(|&a, &b| dist(cands[a], cands[seed]).total_cmp(&dist(cands[b], cands[seed])));
    let v = |a: usize, b: usize| Vector2::new(cands[b][0] - cands[a][0], cands[b][1] - cands[a][1]);
    // A lattice axis runs along an edge: across its middle one side is black, the other white.
    // (A diagonal's middle is a square's centre, alike on both sides.) A sheared view can make a
    // diagonal shorter than an axis, so the axes are told by the image, not by length.
    let (lo, hi) = img
        .pixels
        .iter()
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(l, h), &p| {
            (l.min(p), h.max(p))
        });
    let is_axis = |from: [f64; 2], d: Vector2<f64>| {
        let m = Vector2::new(from[0], from[1]) + d * 0.5;
        let n = Vector2::new(-d.y, d.x) * 0.25;
        let (a, b) = (m + n, m - n);
        let diff = sample(&s, img.width, img.height, a.x, a.y)
            - sample(&s, img.width, img.height, b.x, b.y);
        diff.abs() > 0.3 * (hi - lo) as f64
    };
    let axes: Vec<Vector2<f64>> = near
        .iter()
        .take(12)
        .map(|&k| v(seed, k))
        .filter(|d| is_axis(cands[seed], *d))
        .collect();
    let Some(&e1) = axes.first() else {
        return Err(TargetError::Incomplete { found: 1, expected });
    };
    let e2 = axes
        .iter()
        .copied()
        .find(|d| (d.dot(&e1) / (d.norm() * e1.norm())).abs() < 0.9)
        .ok_or(TargetError::Incomplete { found: 1, expected })?;
    let mut label: HashMap<(i32, i32), usize> = HashMap::new();
    let mut of: Vec<Option<(i32, i32)>> = vec![None; n];
    let mut vecs: Vec<(Vector2<f64>, Vector2<f64>)> = vec![(e1, e2); n];
    label.insert((0, 0), seed);
    of[seed] = Some((0, 0));
    let mut queue = std::collections::VecDeque::from([seed]);
    while let Some(k) = queue.pop_front() {
        let (i, j) = of[k].unwrap();
        let (a, b) = vecs[k];
        for (di, dj, step) in [(1, 0, a), (-1, 0, -a), (0, 1, b), (0, -1, -b)] {
            let want = Vector2::new(cands[k][0], cands[k][1]) + step;
            let tol = 0.3 * step.norm();
            let hit = (0..n)
                .filter(|&m| dist(cands[m], [want.x, want.y]) < tol)
                .min_by(|&p, &q| {
                    dist(cands[p], [want.x, want.y]).total_cmp(&dist(cands[q], [want.x, want.y]))
                });
            let Some(m) = hit else { continue };
            let key = (i + di, j + dj);
            match (of[m], label.get(&key)) {
                (Some(l), _) if l != key => {
                    return Err(TargetError::NotAGrid {
                        cols: board.cols,
                        rows: board.rows,
                        why: format!(
                            "corner at ({:.0}, {:.0}) reached as two lattice positions",
                            cands[m][0], cands[m][1]
                        ),
                    });
                }
                (Some(_), _) => {}
                (None, Some(_)) => {}
                (None, None) => {
                    of[m] = Some(key);
                    label.insert(key, m);
                    let d = v(k, m) * if di + dj < 0 { -1.0 } else { 1.0 };
                    vecs[m] = if di != 0 { (d, b) } else { (a, d) };
                    queue.push_back(m);
                }
            }
        }
    }
    let found = label.len();
    let (i0, i1) = label
        .keys()
        .fold((i32::MAX, i32::MIN), |(l, h), k| (l.min(k.0), h.max(k.0)));
    let (j0, j1) = label
        .keys()
        .fold((i32::MAX, i32::MIN), |(l, h), k| (l.min(k.1), h.max(k.1)));
    let (span_i, span_j) = ((i1 - i0 + 1) as u32, (j1 - j0 + 1) as u32);
    let transposed = match (span_i, span_j) {
        (c, r) if c == board.cols && r == board.rows => false,
        (r, c) if c == board.cols && r == board.rows => true,
        _ => {
            return Err(if found < expected {
                TargetError::Incomplete { found, expected }
            } else {
                TargetError::NotAGrid {
                    cols: board.cols,
                    rows: board.rows,
                    why: format!("the lattice spans {span_i} × {span_j}"),
                }
            });
        }
    };
    if found != expected {
        return Err(TargetError::Incomplete { found, expected });
    }
    // Board (i, j) of each lattice label.
    let (cols, rows) = (board.cols as i32, board.rows as i32);
    let to_board = |l: (i32, i32), flip_i: bool, flip_j: bool| {
        let (a, b) = if transposed {
            (l.1 - j0, l.0 - i0)
        } else {
            (l.0 - i0, l.1 - j0)
        };
        (
            if flip_i { cols - 1 - a } else { a },
            if flip_j { rows - 1 - b } else { b },
        )
    };
    let ordered = |flip_i: bool, flip_j: bool| -> Vec<[f64; 2]> {
        let mut out = vec![[0.0; 2]; expected];
        for (l, &m) in &label {
            let (a, b) = to_board(*l, flip_i, flip_j);
            out[(b * cols + a) as usize] = cands[m];
        }
        out
    };
    // Handedness: the board is never seen mirrored, so x × y (image, y down) is positive.
    let mut pts = ordered(false, false);
    let c = board.cols as usize;
    let (ex, ey) = (
        Vector2::new(pts[1][0] - pts[0][0], pts[1][1] - pts[0][1]),
        Vector2::new(pts[c][0] - pts[0][0], pts[c][1] - pts[0][1]),
    );
    let (mut fi, mut fj) = (false, ex.perp(&ey) < 0.0);
    pts = ordered(fi, fj);
    // The 180° turn: the square (0, 0)–(1, 1) is black, its neighbour (1, 0)–(2, 1) white.
    let centre = |ks: [usize; 4]| {
        let (x, y) = ks.iter().fold((0.0, 0.0), |(x, y), &k| {
            (x + pts[k][0] / 4.0, y + pts[k][1] / 4.0)
        });
        sample(&s, img.width, img.height, x, y)
    };
    if centre([0, 1, c, c + 1]) > centre([1, 2, c + 1, c + 2]) {
        fi = !fi;
        fj = !fj;
        pts = ordered(fi, fj);
    }
    // Sub-pixel, in a window a quarter of the local spacing (at most 12 px).
    let sub = blur(img.pixels, img.width, img.height, 0.7);
    pts.iter()
        .enumerate()
        .map(|(k, p)| {
            let nb = if k % c + 1 < c { k + 1 } else { k - 1 };
            let spacing = dist(pts[nb], *p);
            let r = (0.25 * spacing).clamp(3.0, 12.0) as usize;
            refine(&sub, img.width, img.height, *p, r).ok_or(TargetError::NotAGrid {
                cols: board.cols,
                rows: board.rows,
                why: format!(
                    "corner {k} at ({:.0}, {:.0}) could not be refined",
                    p[0], p[1]
                ),
            })
        })
        .collect()
}

/// The median 10–90% width, in pixels, of the edges between adjacent corners (across each
/// edge's middle, on the raw image): about 2.56·σ for a Gaussian blur of σ, plus the pixel.
pub fn edge_width_px(img: &Gray, board: &Board, corners: &[[f64; 2]]) -> f64 {
    let (w, h, c) = (img.width, img.height, board.cols as usize);
    let mut widths = Vec::new();
    for k in 0..corners.len() {
        let (i, j) = (k % c, k / c);
        for nb in [
            (i + 1 < c).then_some(k + 1),
            (j + 1 < board.rows as usize).then_some(k + c),
        ]
        .into_iter()
        .flatten()
        {
            let (a, b) = (Vector2::from(corners[k]), Vector2::from(corners[nb]));
            let m = (a + b) * 0.5;
            let along = b - a;
            let n = Vector2::new(-along.y, along.x).normalize();
            let half = 0.3 * along.norm();
            let steps = (2.0 * half / 0.25) as usize;
            let prof: Vec<f64> = (0..=steps)
                .map(|t| {
                    let p = m + n * (-half + t as f64 * 0.25);
                    sample(img.pixels, w, h, p.x, p.y)
                })
                .collect();
            let (lo, hi) = (
                prof[..steps / 4].iter().sum::<f64>() / (steps / 4) as f64,
                prof[3 * steps / 4..].iter().sum::<f64>() / (steps + 1 - 3 * steps / 4) as f64,
            );
            if (hi - lo).abs() < 1e-6 {
                continue;
            }
            let frac: Vec<f64> = prof.iter().map(|v| (v - lo) / (hi - lo)).collect();
            let cross = |level: f64| {
                frac.iter()
                    .position(|&f| f >= level)
                    .map(|t| t as f64 * 0.25)
            };
            if let (Some(t10), Some(t90)) = (cross(0.1), cross(0.9)) {
                widths.push((t90 - t10).abs());
            }
        }
    }
    if widths.is_empty() {
        return f64::INFINITY;
    }
    widths.sort_by(f64::total_cmp);
    widths[widths.len() / 2]
}

#[cfg(test)]
mod tests {
    use super::*;

    const BOARD: Board = Board {
        cols: 7,
        rows: 4,
        pitch_mm: 1.0,
    };

    /// An ideal board image (16 × 16 samples per pixel, no blur or noise): 20 px squares,
    /// corner (0, 0) at (50.3, 40.7), turned by 0.1 rad. The refinement's own error here is up
    /// to 0.061 px, depending on where a corner falls within its pixel (the gradient method's
    /// bias with an interpolated window; 0.08 asserted, and 0 when a corner sits on a pixel
    /// centre). Saddle fits and integer-pixel windows were tried: better here (0.008–0.03 px)
    /// but worse on rendered views or failing on blurred ones.
    fn ideal(w: usize, h: usize) -> (Vec<f32>, Vec<[f64; 2]>) {
        let (ox, oy, s, a) = (50.3, 40.7, 20.0, 0.1f64);
        let (c, sn) = (a.cos(), a.sin());
        let to_board = |x: f64, y: f64| {
            let (dx, dy) = (x - ox, y - oy);
            ((c * dx + sn * dy) / s, (-sn * dx + c * dy) / s)
        };
        let mut img = vec![0f32; w * h];
        for y in 0..h {
            for x in 0..w {
                // 16 × 16 samples per pixel.
                let mut acc = 0.0;
                for k in 0..256 {
                    let (sx, sy) = (
                        (k % 16) as f64 / 16.0 - 0.46875,
                        (k / 16) as f64 / 16.0 - 0.46875,
                    );
                    let (bx, by) = to_board(x as f64 + sx, y as f64 + sy);
                    acc += BOARD.albedo(bx, by).unwrap_or(0.0);
                }
                img[y * w + x] = (200.0 * acc / 256.0) as f32;
            }
        }
        let truth = (0..BOARD.len())
            .map(|k| {
                let [bx, by] = BOARD.corner_mm(k);
                let (u, v) = (bx * s, by * s);
                [ox + c * u - sn * v, oy + sn * u + c * v]
            })
            .collect();
        (img, truth)
    }

    #[test]
    fn an_ideal_board_is_found_in_order_within_0_08_px() {
        let (w, h) = (240, 160);
        let (img, truth) = ideal(w, h);
        let gray = Gray {
            width: w,
            height: h,
            pixels: &img,
        };
        let got = detect(&gray, &BOARD).unwrap();
        for (k, (g, t)) in got.iter().zip(&truth).enumerate() {
            let e = (g[0] - t[0]).hypot(g[1] - t[1]);
            assert!(e < 0.08, "corner {k}: {g:?} vs {t:?}");
        }
        // Turned by 180°, the labels follow the board, not the image.
        let turned: Vec<f32> = img.iter().rev().copied().collect();
        let gray = Gray {
            width: w,
            height: h,
            pixels: &turned,
        };
        let got = detect(&gray, &BOARD).unwrap();
        let (tw, th) = ((w - 1) as f64, (h - 1) as f64);
        for (g, t) in got.iter().zip(&truth) {
            assert!((g[0] - (tw - t[0])).hypot(g[1] - (th - t[1])) < 0.08);
        }
    }

    #[test]
    fn images_without_a_board_are_refused_not_panicked_on() {
        let cases: Vec<(usize, usize, Vec<f32>)> = vec![
            (64, 48, vec![0.0; 64 * 48]),
            (64, 48, vec![255.0; 64 * 48]),
            (
                200,
                100,
                (0..20_000)
                    .map(|i| ((i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15) >> 56) as f32)
                    .collect(),
            ),
            (8, 8, vec![0.0; 64]),
        ];
        for (w, h, px) in &cases {
            let g = Gray {
                width: *w,
                height: *h,
                pixels: px,
            };
            assert!(detect(&g, &BOARD).is_err(), "{w} × {h}");
        }
        // A cut-off board: its corners counted.
        let (w, h) = (240, 160);
        let (mut img, _) = ideal(w, h);
        for y in 0..h {
            for x in 150..w {
                img[y * w + x] = 0.0;
            }
        }
        let g = Gray {
            width: w,
            height: h,
            pixels: &img,
        };
        match detect(&g, &BOARD) {
            Err(TargetError::Incomplete {
                found,
                expected: 28,
            }) => assert!(found < 28),
            other => panic!("{other:?}"),
        }
        // Clutter: a fine checker of 6 px squares, far more X-junctions than any board has.
        let (cw, ch) = (720, 720);
        let clutter: Vec<f32> = (0..cw * ch)
            .map(|i| (((i % cw) / 6 + (i / cw) / 6) % 2) as f32 * 200.0)
            .collect();
        let g2 = Gray {
            width: cw,
            height: ch,
            pixels: &clutter,
        };
        match detect(&g2, &BOARD) {
            Err(TargetError::NotAGrid { why, .. }) => assert!(why.contains("corner-like"), "{why}"),
            other => panic!("{other:?}"),
        }
        let bad = Board {
            cols: 6,
            rows: 4,
            pitch_mm: 1.0,
        };
        assert!(matches!(detect(&g, &bad), Err(TargetError::Board(_))));
    }
}
