//! Fringe orders grown from reliable pixels to their neighbours (a temporal–spatial hybrid).
//!
//! Temporal unwrapping fixes each pixel's fringe order from its own coarser level; where that
//! prediction is too noisy to trust (a dim pixel, a 3-step scheme with a large frequency ratio),
//! the fine phase itself is still precise. Such a pixel takes its order from an already ordered
//! 4-neighbour: on a smooth surface the fine phase changes by much less than π between adjacent
//! pixels, so `a_i = a_j + wrap(φ_i − φ_j)` is exact. The growth starts from the *seeds*, pixels
//! whose temporal order passed a test that a wrong order fails with probability ~1e-9
//! ([`super::phase`]), and crosses only steps below `max_step_rad`, so it does not cross fringe
//! discontinuities (occluding edges show as large wrapped steps). At a silhouette seen at a
//! grazing angle, though, the phase can advance by a whole period between two pixels and alias to
//! a small step; so a grown value must also agree with the pixel's own temporal prediction within
//! `tol` (3σ of that prediction, where it says anything at all), and growth neither starts from
//! nor enters a pixel on the rim of the lit region (next to a pixel the caller marks as a rim
//! pixel: unlit, saturated, washed out), where such mixed silhouette pixels sit. Breadth-first from every seed at
//! once keeps the paths short (a few pixels in practice).

use std::collections::VecDeque;
use std::f32::consts::PI;

/// Pixel state for the growth.
pub const SEED: u8 = 0;
/// Fine phase usable, order not yet known.
pub const CANDIDATE: u8 = 1;
/// Ordered by growth.
pub const GROWN: u8 = 5;

/// The per-pixel data the growth reads.
pub struct GrowthInput<'a> {
    /// The finest level's wrapped phase.
    pub wrapped: &'a [f32],
    /// Each candidate's own (noisy) temporal prediction of its absolute phase, and how far a
    /// grown value may be from it (infinite where the prediction says nothing).
    pub predicted: &'a [f32],
    pub tolerance: &'a [f32],
    /// The states that end the lit region (growth stays one pixel away from them).
    pub rim_states: &'a [u8],
}

impl GrowthInput<'_> {
    fn rim(&self, s: u8) -> bool {
        self.rim_states.contains(&s)
    }
}

/// Grows orders into `CANDIDATE` pixels of a `width`-wide image. `abs` is the absolute phase
/// (valid at seeds; written at the pixels reached, which become `GROWN`). Returns the number of
/// pixels reached; unreached candidates keep `CANDIDATE`.
pub fn grow_orders(
    width: usize,
    state: &mut [u8],
    input: &GrowthInput,
    abs: &mut [f32],
    max_step_rad: f32,
) -> usize {
    let wrapped = input.wrapped;
    let n = state.len();
    let h = n / width.max(1);
    if !state.contains(&CANDIDATE) {
        return 0;
    }
    let on_rim = |state: &[u8], i: usize| neighbours(i, width, h).any(|j| input.rim(state[j]));
    let mut queue: VecDeque<u32> = VecDeque::new();
    // Only seeds that touch a candidate start the growth.
    for i in 0..n {
        if state[i] == SEED
            && neighbours(i, width, h).any(|j| state[j] == CANDIDATE)
            && !on_rim(state, i)
        {
            queue.push_back(i as u32);
        }
    }
    let mut reached = 0;
    while let Some(j) = queue.pop_front() {
        let j = j as usize;
        for i in neighbours(j, width, h) {
            if state[i] != CANDIDATE || on_rim(state, i) {
                continue;
            }
            let mut d = wrapped[i] - wrapped[j];
            d -= 2.0 * PI * (d * (0.5 / PI)).round();
            let a = abs[j] + d;
            if d.abs() > max_step_rad || (a - input.predicted[i]).abs() > input.tolerance[i] {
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

fn neighbours(i: usize, w: usize, h: usize) -> impl Iterator<Item = usize> {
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
    /// (a step larger than `max_step_rad` once wrapped) stops it.
    #[test]
    fn ramp_grows_exactly_and_stops_at_a_cliff() {
        let (w, h) = (50usize, 3usize);
        let truth: Vec<f32> = (0..w * h)
            .map(|i| {
                let c = (i % w) as f32;
                0.3 * c + if c >= 40.0 { 2.0 * PI + 2.0 } else { 0.0 }
            })
            .collect();
        let wrapped: Vec<f32> = truth
            .iter()
            .map(|a| a - 2.0 * PI * (a / (2.0 * PI)).floor())
            .collect();
        let mut state = vec![CANDIDATE; w * h];
        let mut abs = vec![f32::NAN; w * h];
        for r in 0..h {
            state[r * w + 5] = SEED;
            abs[r * w + 5] = truth[r * w + 5];
        }
        // Row 1's pixel 20 predicts itself a period off, within a tolerance that excludes the
        // grown value: it stays a candidate, and the row grows around it no further.
        let mut predicted = truth.clone();
        predicted[w + 20] += 2.0 * PI;
        let mut tolerance = vec![f32::INFINITY; w * h];
        tolerance[w + 20] = 3.0;
        let input = GrowthInput {
            wrapped: &wrapped,
            predicted: &predicted,
            tolerance: &tolerance,
            rim_states: &[],
        };
        let reached = grow_orders(w, &mut state, &input, &mut abs, 1.0);
        assert_eq!(state[w + 20], CANDIDATE);
        state[w + 20] = GROWN;
        abs[w + 20] = truth[w + 20];
        assert_eq!(reached, h * 39 - 1);
        for i in 0..w * h {
            if i % w < 40 {
                assert!(
                    (abs[i] - truth[i]).abs() < 1e-4,
                    "{i}: {} {}",
                    abs[i],
                    truth[i]
                );
            } else {
                assert_eq!(state[i], CANDIDATE);
            }
            if i % w < 40 && i % w != 5 {
                assert_eq!(state[i], GROWN);
            }
        }
    }
}
