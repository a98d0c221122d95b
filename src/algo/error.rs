//! Errors of the algorithm stages: they describe what is wrong with the data.

#[derive(Debug, thiserror::Error, PartialEq)]
pub enum AlgoError {
    #[error("the cloud is empty")]
    Empty,
    #[error("{got} points, but at least {need} are needed ({why})")]
    TooFewPoints {
        need: usize,
        got: usize,
        why: &'static str,
    },
    #[error("point {index} has a non-finite coordinate {value:?}")]
    NonFinite { index: usize, value: [f32; 3] },
    #[error("the points are degenerate: {0}")]
    Degenerate(String),
    /// A stage's work, derived from the cloud and the config, is past a `crate::limits` bound;
    /// checked before the stage allocates anything.
    #[error("too much work: {0}")]
    TooMuchWork(String),
}

/// Checks a cloud is usable by the neighbourhood stages: finite, at least `k + 1` points,
/// and spread in three dimensions (not all on a line or a plane).
pub fn check_cloud(points: &[[f32; 3]], k: usize) -> Result<(), AlgoError> {
    if points.is_empty() {
        return Err(AlgoError::Empty);
    }
    if let Some((index, p)) = points
        .iter()
        .enumerate()
        .find(|(_, p)| !p.iter().all(|v| v.is_finite()))
    {
        return Err(AlgoError::NonFinite { index, value: *p });
    }
    if points.len() <= k {
        return Err(AlgoError::TooFewPoints {
            need: k + 1,
            got: points.len(),
            why: "k neighbours per point",
        });
    }
    let pca = super::normals::pca(
        points
            .iter()
            .map(|p| [p[0] as f64, p[1] as f64, p[2] as f64]),
    );
    let [l0, l1, l2] = pca.eigenvalues;
    // Relative spread along the weakest axes, in units of the strongest one.
    if l1 <= 1e-10 * l2 {
        return Err(AlgoError::Degenerate("all points lie on a line".into()));
    }
    if l0 <= 1e-10 * l2 {
        return Err(AlgoError::Degenerate("all points lie on a plane".into()));
    }
    Ok(())
}
