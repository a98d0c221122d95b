//! k nearest neighbours of every point (kiddo's immutable k-d tree, batch queries on all cores).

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
    if p.k == 0 {
        return Err(AlgoError::Degenerate("k must be at least 1".into()));
    }
    check_cloud(points, p.k)?;
    let index = KnnIndex::new(points)?;
    let k = p.k;
    let mut idx = vec![0u32; points.len() * k];
    let mut d2 = vec![0f32; points.len() * k];
    idx.par_chunks_mut(k)
        .zip(d2.par_chunks_mut(k))
        .enumerate()
        .for_each(|(i, (oi, od))| {
            let found = index.nearest(&points[i], k + 1);
            // Drop the point itself (or one exact duplicate of it, which is equivalent).
            let mut it = found.into_iter().filter(|(j, _)| *j as usize != i);
            for (a, b) in oi.iter_mut().zip(od.iter_mut()) {
                let (j, d) = it.next().unwrap_or((i as u32, 0.0));
                *a = j;
                *b = d;
            }
        });
    Ok(Neighbours {
        k,
        index: idx,
        dist2: d2,
    })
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
