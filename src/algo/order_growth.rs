//! Fringe orders grown from reliable pixels to their neighbours (a temporal–spatial hybrid).
//!
//! Temporal unwrapping fixes each pixel's fringe order from its own coarser level; where that
//! prediction is too noisy to trust (a dim pixel, a 3-step scheme with a large frequency ratio),
//! the fine phase itself is still precise. Such a pixel takes its order from an already ordered
//! 4-neighbour: on a smooth surface the fine phase changes by much less than π between adjacent
//! pixels, so `a_i = a_j + wrap(φ_i − a_j)` is exact. The growth starts from the *seeds*, pixels
//! whose temporal order passed a test that a wrong order fails with probability ~1e-9
//! ([`super::decode`]), and crosses only steps below `max_step_rad`, so it does not cross fringe
//! discontinuities (occluding edges show as large wrapped steps). At a silhouette seen at a
//! grazing angle, though, the phase can advance by a whole period between two pixels and alias to
//! a small step; so a grown value must also agree with the pixel's own temporal prediction within
//! its tolerance (3σ of that prediction, where it says anything at all), and growth neither
//! starts from nor enters a pixel next to a rim state (unlit, saturated, washed out), where such
//! mixed silhouette pixels sit. Breadth-first from every seed at once keeps the paths short.

use std::collections::VecDeque;
use std::f32::consts::PI;

/// Pixel state: order trusted from its own temporal unwrapping.
pub const SEED: u8 = 0;
/// Fine phase usable, order not yet known.
pub const CANDIDATE: u8 = 1;
/// Ordered by growth.
pub const GROWN: u8 = 5;

/// A pixel whose order is to be grown.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Candidate {
    /// Pixel index, row-major.
    pub index: u32,
    /// The finest level's wrapped phase there.
    pub wrapped: f32,
    /// Its own (noisy) temporal prediction of its absolute phase, and how far a grown value may
    /// be from it (infinite where the prediction says nothing).
    pub predicted: f32,
    pub tolerance: f32,
}

/// Grows orders into the `candidates` (sorted by index; their pixels are `CANDIDATE` in
/// `state`) of a `width`-wide image. `abs` holds the absolute phase of ordered pixels and is
/// written at the pixels reached, which become `GROWN`. Returns the number of pixels reached.
pub fn grow_orders(
    width: usize,
    state: &mut [u8],
    candidates: &[Candidate],
    abs: &mut [f32],
    max_step_rad: f32,
    rim_states: &[u8],
) -> usize {
    let h = state.len() / width.max(1);
    if candidates.is_empty() {
        return 0;
    }
    let on_rim =
        |state: &[u8], i: usize| neighbours(i, width, h).any(|j| rim_states.contains(&state[j]));
    let find = |i: usize| {
        candidates
            .binary_search_by_key(&(i as u32), |c| c.index)
            .ok()
            .map(|k| &candidates[k])
    };
    // The seeds that touch a candidate start the growth.
    let mut queue: VecDeque<u32> = VecDeque::new();
    for c in candidates {
        for j in neighbours(c.index as usize, width, h) {
            if state[j] == SEED && !on_rim(state, j) {
                queue.push_back(j as u32);
            }
        }
    }
    let mut reached = 0;
    while let Some(j) = queue.pop_front() {
        let j = j as usize;
        for i in neighbours(j, width, h) {
            if state[i] != CANDIDATE || on_rim(state, i) {
                continue;
            }
            let Some(c) = find(i) else { continue };
            let mut d = c.wrapped - abs[j];
            d -= 2.0 * PI * (d * (0.5 / PI)).round();
            let a = abs[j] + d;
            if d.abs() > max_step_rad || (a - c.predicted).abs() > c.tolerance {
                continue;
            }
            abs[i] = a;
            state[i] = GROWN;
            reached += 1;
            queue.push_back(i as u32);
        }
    }
    reached
}

/// The 4-neighbours of pixel `i` of a `w × h` row-major image.
pub(crate) fn neighbours(i: usize, w: usize, h: usize) -> impl Iterator<Item = usize> {
    let (r, c) = (i / w, i % w);
    [
        (c > 0).then(|| i - 1),
        (c + 1 < w).then(|| i + 1),
        (r > 0).then(|| i - w),
        (r + 1 < h).then(|| i + w),
    ]
    .into_iter()
    .flatten()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A phase ramp with one seed per row grows to the whole row exactly; a 2π + 2 rad cliff
    /// (a step larger than `max_step_rad` once wrapped) stops it, and so does a pixel whose own
    /// prediction excludes the grown value.
    #[test]
    fn ramp_grows_exactly_and_stops_at_a_cliff() {
        let (w, h) = (50usize, 3usize);
        let truth: Vec<f32> = (0..w * h)
            .map(|i| {
                let c = (i % w) as f32;
                0.3 * c + if c >= 40.0 { 2.0 * PI + 2.0 } else { 0.0 }
            })
            .collect();
        let wrapped = |a: f32| a - 2.0 * PI * (a / (2.0 * PI)).floor();
        let mut state = vec![CANDIDATE; w * h];
        let mut abs = vec![f32::NAN; w * h];
        for r in 0..h {
            state[r * w + 5] = SEED;
            abs[r * w + 5] = truth[r * w + 5];
        }
        // Row 1's pixel 20 predicts itself a period off, within a tolerance that excludes the
        // grown value: it stays a candidate, and row 1 grows past it only through rows 0 and 2.
        let candidates: Vec<Candidate> = (0..w * h)
            .filter(|&i| state[i] == CANDIDATE)
            .map(|i| Candidate {
                index: i as u32,
                wrapped: wrapped(truth[i]),
                predicted: truth[i] + if i == w + 20 { 2.0 * PI } else { 0.0 },
                tolerance: if i == w + 20 { 3.0 } else { f32::INFINITY },
            })
            .collect();
        let reached = grow_orders(w, &mut state, &candidates, &mut abs, 1.0, &[]);
        assert_eq!(state[w + 20], CANDIDATE);
        assert_eq!(reached, h * 39 - 1);
        for i in 0..w * h {
            if i % w >= 40 {
                assert_eq!(state[i], CANDIDATE);
            } else if i != w + 20 && i % w != 5 {
                assert_eq!(state[i], GROWN);
                assert!(
                    (abs[i] - truth[i]).abs() < 1e-4,
                    "{i}: {} {}",
                    abs[i],
                    truth[i]
                );
            }
        }
    }

    /// Growth stays off the rim: a candidate beside a rim-state pixel is not reached.
    #[test]
    fn growth_avoids_the_rim() {
        let w = 5;
        let mut state = vec![SEED, CANDIDATE, CANDIDATE, CANDIDATE, 7];
        let mut abs = vec![0.1, f32::NAN, f32::NAN, f32::NAN, f32::NAN];
        let candidates: Vec<Candidate> = (1..4)
            .map(|i| Candidate {
                index: i,
                wrapped: 0.1 + 0.2 * i as f32,
                predicted: 0.0,
                tolerance: f32::INFINITY,
            })
            .collect();
        let reached = grow_orders(w, &mut state, &candidates, &mut abs, 1.0, &[7]);
        assert_eq!(reached, 2);
        assert_eq!(state[3], CANDIDATE);
    }
}
