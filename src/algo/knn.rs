//! k nearest neighbours of every point: kiddo's immutable k-d tree (batch queries on all cores)
//! for any cloud, and for a scan's cloud, whose points sit on its cameras' pixel grids, a search
//! of the grid around each point's own pixel ([`grid_neighbours`]).

use super::error::{AlgoError, check_cloud};
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;
use std::num::NonZeroUsize;

/// Options: the neighbourhood size (the thesis uses 9).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct KnnParams {
    pub k: usize,
}

impl Default for KnnParams {
    fn default() -> Self {
        KnnParams { k: 9 }
    }
}

/// Each point's k nearest other points, nearest first.
#[derive(Clone, Debug, PartialEq)]
pub struct Neighbours {
    pub k: usize,
    /// n × k indices.
    pub index: Vec<u32>,
    /// n × k squared distances, mm².
    pub dist2: Vec<f32>,
}

impl Neighbours {
    pub fn of(&self, i: usize) -> &[u32] {
        &self.index[i * self.k..(i + 1) * self.k]
    }

    pub fn len(&self) -> usize {
        self.index.len() / self.k.max(1)
    }

    pub fn is_empty(&self) -> bool {
        self.index.is_empty()
    }
}

/// A reusable k-d tree over a cloud, for repeated queries.
pub struct KnnIndex {
    tree: ImmutableKdTree<f32, 3>,
}

impl KnnIndex {
    pub fn new(points: &[[f32; 3]]) -> Result<KnnIndex, AlgoError> {
        let tree = ImmutableKdTree::new_from_slice(points)
            .map_err(|e| AlgoError::Degenerate(format!("k-d tree construction failed: {e:?}")))?;
        Ok(KnnIndex { tree })
    }

    /// The `n` nearest points to `q` (itself included if it is in the cloud), nearest first.
    pub fn nearest(&self, q: &[f32; 3], n: usize) -> Vec<(u32, f32)> {
        let Some(n) = NonZeroUsize::new(n) else {
            return Vec::new();
        };
        self.tree
            .query(q)
            .nearest_n::<SquaredEuclidean<f32>>(n)
            .execute()
            .into_iter()
            .map(|r| (r.item, r.distance))
            .collect()
    }
}

/// Finds every point's `k` nearest neighbours (excluding itself).
pub fn find_neighbours(points: &[[f32; 3]], p: &KnnParams) -> Result<Neighbours, AlgoError> {
    check_query(points, p)?;
    let index = KnnIndex::new(points)?;
    Ok(fill_neighbours(
        points.len(),
        p.k,
        || (),
        |_, i, oi, od| {
            let found = index.nearest(&points[i], p.k + 1);
            // Drop the point itself (or one exact duplicate of it, which is equivalent).
            let mut it = found.into_iter().filter(|(j, _)| *j as usize != i);
            for (a, b) in oi.iter_mut().zip(od.iter_mut()) {
                let (j, d) = it.next().unwrap_or((i as u32, 0.0));
                *a = j;
                *b = d;
            }
        },
    ))
}

/// What every neighbour query requires: k ≥ 1 and a usable cloud of more than k points.
fn check_query(points: &[[f32; 3]], p: &KnnParams) -> Result<(), AlgoError> {
    if p.k == 0 {
        return Err(AlgoError::Degenerate("k must be at least 1".into()));
    }
    check_cloud(points, p.k)
}

/// The neighbour lists of `n` points, each point's `k` indices and squared distances filled by
/// `fill(state, point, indices, distances)` in parallel (`init` makes each thread's state).
fn fill_neighbours<S>(
    n: usize,
    k: usize,
    init: impl Fn() -> S + Sync + Send,
    fill: impl Fn(&mut S, usize, &mut [u32], &mut [f32]) + Sync + Send,
) -> Neighbours {
    let mut index = vec![0u32; n * k];
    let mut dist2 = vec![0f32; n * k];
    index
        .par_chunks_mut(k)
        .zip(dist2.par_chunks_mut(k))
        .enumerate()
        .for_each_init(init, |s, (i, (oi, od))| fill(s, i, oi, od));
    Neighbours { k, index, dist2 }
}

/// Where a scan's points lie on their cameras' pixel grids: each point's (camera, pixel index),
/// as the merge records it, and each camera's grid size.
#[derive(Clone, Copy, Debug)]
pub struct PixelGrid<'a> {
    pub origin: &'a [(u16, u32)],
    /// Per camera: width, height (pixels).
    pub sizes: &'a [(u32, u32)],
}

/// Rings of the grid searched at most around a point (a point with fewer than k neighbours
/// within them takes its k nearest of the whole cloud instead).
pub const GRID_MAX_RINGS: i64 = 12;

/// Every point's `k` nearest other points *of its own camera's grid*, nearest first (ties by
/// index), by searching square rings of grid pixels around its pixel, ring 1, 2, … — a ring
/// with every pixel present whose points are all farther than the k-th nearest so far ends the
/// search (a smooth surface's grid maps rings to nested closed curves, so the rings beyond are
/// farther still), as do two such rings in a row with holes (a hole where a ring's nearest pixel
/// would be could hide a nearer point beyond it), at most [`GRID_MAX_RINGS`] rings. The grid's step is the greatest common divisor of
/// the points' rows and columns (a merge with `stride` s keeps every s-th pixel).
///
/// Against the k-d tree over the same cloud the difference is only where the cameras meet: a
/// point near a seam gets its neighbours from its own camera, none from the camera across the
/// seam — whose points of the same surface differ by the two cameras' calibration and noise, so
/// a normal or curvature fitted across them would fit that offset.
pub fn grid_neighbours(
    points: &[[f32; 3]],
    grid: &PixelGrid,
    p: &KnnParams,
) -> Result<Neighbours, AlgoError> {
    check_query(points, p)?;
    if grid.origin.len() != points.len() {
        return Err(AlgoError::Degenerate(format!(
            "{} pixel origins for {} points",
            grid.origin.len(),
            points.len()
        )));
    }
    // Each camera's pixel → point table (u32::MAX: no point there).
    let mut slot: Vec<Vec<u32>> = grid
        .sizes
        .iter()
        .map(|&(w, h)| vec![u32::MAX; w as usize * h as usize])
        .collect();
    let mut step = 0u32;
    for (i, &(c, px)) in grid.origin.iter().enumerate() {
        let Some(&(w, _)) = grid.sizes.get(c as usize) else {
            return Err(AlgoError::Degenerate(format!(
                "point {i} comes from camera {c}, but there are {} cameras",
                grid.sizes.len()
            )));
        };
        let Some(s) = slot[c as usize].get_mut(px as usize) else {
            return Err(AlgoError::Degenerate(format!(
                "point {i}'s pixel {px} is outside camera {c}'s grid"
            )));
        };
        if *s != u32::MAX {
            return Err(AlgoError::Degenerate(format!(
                "points {} and {i} come from the same pixel {px} of camera {c}",
                *s
            )));
        }
        *s = i as u32;
        if step != 1 {
            step = gcd(gcd(step, px % w), px / w);
        }
    }
    let step = step.max(1) as i64;
    let k = p.k;
    let mut nb = fill_neighbours(
        points.len(),
        k,
        || Vec::with_capacity(k.max(24) + 1),
        |best: &mut Vec<u64>, i, oi, od| {
            best.clear();
            let (c, px) = grid.origin[i];
            let (w, h) = grid.sizes[c as usize];
            let (w, h) = (w as i64, h as i64);
            let (col, row) = (px as i64 % w, px as i64 / w);
            grid_search(
                points,
                &slot[c as usize],
                (w, h),
                (col, row),
                step,
                points[i],
                k,
                best,
            );
            for (n, (a, b)) in oi.iter_mut().zip(od.iter_mut()).enumerate() {
                (*b, *a) = match best.get(n) {
                    Some(&key) => (f32::from_bits((key >> 32) as u32), key as u32),
                    None => (0.0, i as u32),
                };
            }
        },
    );
    // A point with fewer than k points of its own camera within the rings (an island, a sliver
    // at the rim) takes its k nearest of the whole cloud instead: the tree's answer, by brute
    // force when few are short (~100 of a scan's points), else from a tree.
    let short: Vec<usize> = (0..points.len())
        .filter(|&i| nb.index[(i + 1) * k - 1] == i as u32)
        .collect();
    if !short.is_empty() {
        let nearest: Vec<Vec<(u32, f32)>> = if short.len() as u64 * points.len() as u64 <= 1 << 27 {
            short
                .par_iter()
                .map(|&i| {
                    let q = points[i];
                    let mut best: Vec<u64> = Vec::with_capacity(k + 1);
                    for (j, o) in points.iter().enumerate() {
                        if j == i {
                            continue;
                        }
                        let d =
                            (o[0] - q[0]).powi(2) + (o[1] - q[1]).powi(2) + (o[2] - q[2]).powi(2);
                        let key = ((d.to_bits() as u64) << 32) | j as u64;
                        if best.len() == k && key >= best[k - 1] {
                            continue;
                        }
                        let at = best.partition_point(|&b| b < key);
                        best.insert(at, key);
                        best.truncate(k);
                    }
                    best.iter()
                        .map(|&key| (key as u32, f32::from_bits((key >> 32) as u32)))
                        .collect()
                })
                .collect()
        } else {
            let index = KnnIndex::new(points)?;
            short
                .par_iter()
                .map(|&i| {
                    let found = index.nearest(&points[i], k + 1);
                    found
                        .into_iter()
                        .filter(|(j, _)| *j as usize != i)
                        .take(k)
                        .collect()
                })
                .collect()
        };
        for (&i, found) in short.iter().zip(nearest) {
            for (n, (j, d)) in found.into_iter().enumerate() {
                nb.index[i * k + n] = j;
                nb.dist2[i * k + n] = d;
            }
        }
    }
    Ok(nb)
}

/// The ring search of [`grid_neighbours`] around pixel (`col`, `row`) of a `w × h` grid whose
/// pixel → point table is `slot`, for point `q`: the `k` nearest into `best`, as keys (squared distance's bits
/// above the index: a non-negative float's bits order as the float does, so the keys order by
/// distance, then index).
#[allow(clippy::too_many_arguments)]
fn grid_search(
    points: &[[f32; 3]],
    slot: &[u32],
    (w, h): (i64, i64),
    (col, row): (i64, i64),
    step: i64,
    q: [f32; 3],
    k: usize,
    best: &mut Vec<u64>,
) {
    let view = RingView {
        points,
        slot,
        w,
        h,
        col,
        row,
        step,
        q,
    };
    // Rings 1 and 2 (24 pixels) gathered and sorted at once; then ring by ring.
    let (mut ring2_min, mut ring2_present) = (u64::MAX, 0usize);
    view.ring(1, &mut |key| best.push(key));
    view.ring(2, &mut |key| {
        best.push(key);
        ring2_min = ring2_min.min(key);
        ring2_present += 1;
    });
    if best.len() > k {
        best.select_nth_unstable(k - 1);
        best.truncate(k);
    }
    best.sort_unstable();
    // The search ends after a ring that has every one of its 8r pixels and all farther than the
    // k-th nearest, or after two such rings in a row that have holes (holes where the nearest
    // pixels would be could hide nearer points beyond).
    let farther = |min: u64, best: &Vec<u64>| best.len() == k && min > best[k - 1];
    if farther(ring2_min, best) && ring2_present == 16 {
        return;
    }
    let mut farther_rings = usize::from(ring2_min != u64::MAX && farther(ring2_min, best));
    for r in 3..=GRID_MAX_RINGS {
        if farther_rings == 2 {
            break;
        }
        let (mut min, mut present) = (u64::MAX, 0usize);
        view.ring(r, &mut |key| {
            min = min.min(key);
            present += 1;
            if best.len() == k && key >= best[k - 1] {
                return;
            }
            let at = best.partition_point(|&b| b < key);
            best.insert(at, key);
            best.truncate(k);
        });
        if farther(min, best) {
            if present == 8 * r as usize {
                break;
            }
            farther_rings += 1;
        } else if min != u64::MAX {
            farther_rings = 0;
        }
    }
}

/// A point's pixel neighbourhood on its camera's grid, for [`grid_search`].
struct RingView<'a> {
    points: &'a [[f32; 3]],
    slot: &'a [u32],
    w: i64,
    h: i64,
    col: i64,
    row: i64,
    step: i64,
    q: [f32; 3],
}

impl RingView<'_> {
    /// Each present pixel of ring `r` (the pixels r steps away in rows or columns) as a key.
    #[inline(always)]
    fn ring<F: FnMut(u64) + ?Sized>(&self, r: i64, f: &mut F) {
        let (lo, hi) = (self.col - r * self.step, self.col + r * self.step);
        self.segment(self.row - r * self.step, lo, hi, self.step, f);
        self.segment(self.row + r * self.step, lo, hi, self.step, f);
        for d in -r + 1..r {
            // An inner row's two ends: the segment from lo to hi stepping 2r·step.
            self.segment(self.row + d * self.step, lo, hi, 2 * r * self.step, f);
        }
    }

    /// The present pixels x0, x0 + dx, … ≤ x1 of grid row y.
    #[inline(always)]
    fn segment<F: FnMut(u64) + ?Sized>(&self, y: i64, x0: i64, x1: i64, dx: i64, f: &mut F) {
        if y < 0 || y >= self.h {
            return;
        }
        let x1 = x1.min(self.w - 1);
        let mut x = x0;
        while x < 0 {
            x += dx;
        }
        let line = &self.slot[(y * self.w) as usize..((y + 1) * self.w) as usize];
        let q = self.q;
        while x <= x1 {
            let j = line[x as usize];
            if j != u32::MAX {
                let o = self.points[j as usize];
                let d = (o[0] - q[0]).powi(2) + (o[1] - q[1]).powi(2) + (o[2] - q[2]).powi(2);
                f(((d.to_bits() as u64) << 32) | j as u64);
            }
            x += dx;
        }
    }
}

fn gcd(a: u32, b: u32) -> u32 {
    if b == 0 { a } else { gcd(b, a % b) }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grid_neighbours_are_the_adjacent_points() {
        // A 10 × 10 grid of spacing 1 on a gently curved sheet: the 4 nearest are the 4-neighbours.
        let pts: Vec<[f32; 3]> = (0..100)
            .map(|i| {
                let (x, y) = ((i % 10) as f32, (i / 10) as f32);
                [x, y, 0.001 * (x * x + y * y)]
            })
            .collect();
        let n = find_neighbours(&pts, &KnnParams { k: 4 }).unwrap();
        let mut nb: Vec<u32> = n.of(55).to_vec();
        nb.sort();
        assert_eq!(nb, vec![45, 54, 56, 65]);
        assert!(
            n.dist2[55 * 4..56 * 4]
                .iter()
                .all(|d| (d - 1.0).abs() < 0.05)
        );
    }

    /// A camera grid's points on a curved sheet, 3:1 anisotropic (an oblique view), with holes,
    /// every `stride`-th pixel kept: (points, origins, grid size).
    type Sheet = (Vec<[f32; 3]>, Vec<(u16, u32)>, (u32, u32));

    fn sheet(stride: usize) -> Sheet {
        let (w, h) = (70u32, 50u32);
        let (mut pts, mut origin) = (Vec::new(), Vec::new());
        for row in (0..h as usize).step_by(stride) {
            for col in (0..w as usize).step_by(stride) {
                let hole = (col * 7 + row * 13) % 11 == 0 || (20..26).contains(&col) && row < 30;
                if hole {
                    continue;
                }
                let (x, y) = (col as f32 * 0.05, row as f32 * 0.15);
                pts.push([x, y, 0.4 * (1.3 * x).sin() + 0.1 * y * y]);
                origin.push((0u16, (row * w as usize + col) as u32));
            }
        }
        (pts, origin, (w, h))
    }

    /// The k nearest of the same points by brute force, ordered as [`grid_neighbours`] orders.
    fn brute(pts: &[[f32; 3]], k: usize) -> Vec<Vec<(f32, u32)>> {
        (0..pts.len())
            .map(|i| {
                let q = pts[i];
                let mut all: Vec<(f32, u32)> = (0..pts.len())
                    .filter(|&j| j != i)
                    .map(|j| {
                        let o = pts[j];
                        let d =
                            (o[0] - q[0]).powi(2) + (o[1] - q[1]).powi(2) + (o[2] - q[2]).powi(2);
                        (d, j as u32)
                    })
                    .collect();
                all.sort_by(|a, b| a.partial_cmp(b).unwrap());
                all.truncate(k);
                all
            })
            .collect()
    }

    #[test]
    fn grid_neighbours_of_one_camera_are_the_exact_nearest() {
        for (stride, k) in [(1, 9), (1, 24), (2, 9), (3, 6)] {
            let (pts, origin, size) = sheet(stride);
            let sizes = [size];
            let grid = PixelGrid {
                origin: &origin,
                sizes: &sizes,
            };
            let got = grid_neighbours(&pts, &grid, &KnnParams { k }).unwrap();
            let want = brute(&pts, k);
            for (i, w) in want.iter().enumerate() {
                let g: Vec<(f32, u32)> = (0..k)
                    .map(|n| (got.dist2[i * k + n], got.index[i * k + n]))
                    .collect();
                assert_eq!(&g, w, "stride {stride}, k {k}, point {i}");
            }
            // The k-d tree agrees on the distances (its order among ties is its own).
            let tree = find_neighbours(&pts, &KnnParams { k }).unwrap();
            assert_eq!(tree.dist2, got.dist2, "stride {stride}, k {k}");
        }
    }

    /// A point alone on its camera's grid (a second camera's single pixel, lying on the first
    /// camera's sheet) has no grid neighbours: it gets its k nearest of the whole cloud.
    #[test]
    fn a_point_alone_on_its_grid_gets_the_whole_clouds_nearest() {
        let (mut pts, mut origin, size) = sheet(1);
        pts.push([1.23, 2.34, 0.4 * (1.3f32 * 1.23).sin() + 0.1 * 2.34 * 2.34]);
        origin.push((1, 0));
        let sizes = [size, (4, 4)];
        let grid = PixelGrid {
            origin: &origin,
            sizes: &sizes,
        };
        let k = 9;
        let got = grid_neighbours(&pts, &grid, &KnnParams { k }).unwrap();
        let last = pts.len() - 1;
        let want = &brute(&pts, k)[last];
        let g: Vec<(f32, u32)> = (0..k)
            .map(|n| (got.dist2[last * k + n], got.index[last * k + n]))
            .collect();
        assert_eq!(&g, want);
    }

    #[test]
    fn grid_neighbours_reject_origins_that_do_not_fit() {
        let (pts, mut origin, size) = sheet(1);
        let sizes = [size];
        let run = |o: &[(u16, u32)]| {
            grid_neighbours(
                &pts,
                &PixelGrid {
                    origin: o,
                    sizes: &sizes,
                },
                &KnnParams::default(),
            )
            .unwrap_err()
            .to_string()
        };
        assert!(run(&origin[1..]).contains("pixel origins"));
        origin[5].0 = 1;
        assert!(run(&origin).contains("camera 1"));
        origin[5] = (0, size.0 * size.1);
        assert!(run(&origin).contains("outside"));
        origin[5] = origin[6];
        assert!(run(&origin).contains("same pixel"));
    }

    #[test]
    fn bad_clouds_are_rejected() {
        assert_eq!(
            find_neighbours(&[], &KnnParams::default()),
            Err(AlgoError::Empty)
        );
        let few = vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 1.0]];
        assert!(matches!(
            find_neighbours(&few, &KnnParams::default()),
            Err(AlgoError::TooFewPoints { .. })
        ));
        let mut nan: Vec<[f32; 3]> = (0..50)
            .map(|i| [i as f32, (i * i % 7) as f32, (i % 3) as f32])
            .collect();
        nan[17][1] = f32::NAN;
        assert!(matches!(
            find_neighbours(&nan, &KnnParams::default()),
            Err(AlgoError::NonFinite { index: 17, .. })
        ));
        let line: Vec<[f32; 3]> = (0..50).map(|i| [i as f32, 2.0 * i as f32, 0.0]).collect();
        assert!(
            find_neighbours(&line, &KnnParams::default())
                .unwrap_err()
                .to_string()
                .contains("line")
        );
        let plane: Vec<[f32; 3]> = (0..50)
            .map(|i| [(i % 7) as f32, (i / 7) as f32, 3.0])
            .collect();
        assert!(
            find_neighbours(&plane, &KnnParams::default())
                .unwrap_err()
                .to_string()
                .contains("plane")
        );
    }
}
