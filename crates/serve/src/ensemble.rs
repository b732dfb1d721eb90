//! Temporal ensembling of overlapping action chunks (Zhao et al., "Learning Fine-Grained
//! Bimanual Manipulation with Low-Cost Hardware" (ACT), RSS 2023, §III-C), online as LeRobot's
//! `ACTTemporalEnsembler`.
//!
//! A chunk is predicted at every step; chunk k's i-th action is a prediction for step k + i.
//! The action executed at step t averages every prediction made for t,
//!
//! ```text
//! a_t = Σ_j w_j · â_t^(j) / Σ_j w_j,   w_j = exp(−m · j),
//! ```
//! j = 0 for the oldest prediction, so m > 0 favours older predictions (ACT uses m = 0.01).
//! The running average is kept per future step with its count, as LeRobot does.
use std::collections::VecDeque;

/// The running ensemble of one session.
#[derive(Debug, Clone)]
pub struct TemporalEnsembler {
    /// exp(−m·j), j = 0..chunk_len.
    weights: Vec<f64>,
    /// Cumulative sums of `weights`.
    cumsum: Vec<f64>,
    /// The averaged action of each future step, and how many predictions it holds.
    ensembled: VecDeque<(Vec<f64>, usize)>,
}

impl TemporalEnsembler {
    /// An empty ensemble for chunks of `chunk_len` actions with coefficient `coeff` (m).
    pub fn new(coeff: f64, chunk_len: usize) -> Self {
        let weights: Vec<f64> = (0..chunk_len.max(1)).map(|j| (-coeff * j as f64).exp()).collect();
        let cumsum = weights.iter().scan(0.0, |s, w| Some(*s += w).map(|()| *s)).collect();
        Self { weights, cumsum, ensembled: VecDeque::new() }
    }

    /// Adds the chunk predicted at this step (its first action is for this step) and returns
    /// the action to execute now.
    ///
    /// # Shapes
    /// - `chunk`: chunk_len actions of Da values each; returns Da values.
    pub fn update(&mut self, chunk: &[Vec<f32>]) -> Vec<f32> {
        let max = self.weights.len() - 1;
        for (i, a) in chunk.iter().enumerate() {
            let a: Vec<f64> = a.iter().map(|&x| f64::from(x)).collect();
            match self.ensembled.get_mut(i) {
                Some((avg, count)) => {
                    let c = (*count).min(max);
                    for (m, x) in avg.iter_mut().zip(&a) {
                        *m = (*m * self.cumsum[c - 1] + x * self.weights[c]) / self.cumsum[c];
                    }
                    *count = (*count + 1).min(self.weights.len());
                }
                None => self.ensembled.push_back((a, 1)),
            }
        }
        self.ensembled.pop_front().map(|(a, _)| a.iter().map(|&x| x as f32).collect()).unwrap_or_default()
    }

    /// Forgets every prediction (a new episode).
    pub fn reset(&mut self) {
        self.ensembled.clear();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_chunk_passes_through_and_overlaps_average_with_weights() {
        let mut e = TemporalEnsembler::new(0.5, 3);
        // Step 0: only chunk 0's prediction for step 0.
        assert_eq!(e.update(&[vec![1.0], vec![2.0], vec![3.0]]), vec![1.0]);
        // Step 1: chunk 0 said 2, chunk 1 says 10; weights 1 (older) and exp(-0.5).
        let w1 = (-0.5f64).exp();
        let want = (2.0 + 10.0 * w1) / (1.0 + w1);
        let got = e.update(&[vec![10.0], vec![20.0], vec![30.0]]);
        assert!((f64::from(got[0]) - want).abs() < 1e-6, "{got:?} vs {want}");
        // Step 2: chunk 0 said 3, chunk 1 said 20, chunk 2 says 100.
        let w2 = (-1.0f64).exp();
        let want = (3.0 + 20.0 * w1 + 100.0 * w2) / (1.0 + w1 + w2);
        let got = e.update(&[vec![100.0], vec![0.0], vec![0.0]]);
        assert!((f64::from(got[0]) - want).abs() < 1e-5, "{got:?} vs {want}");
    }

    #[test]
    fn zero_coefficient_is_the_plain_mean_and_reset_forgets() {
        let mut e = TemporalEnsembler::new(0.0, 2);
        e.update(&[vec![0.0, 4.0], vec![2.0, 6.0]]);
        assert_eq!(e.update(&[vec![4.0, 8.0], vec![9.0, 9.0]]), vec![3.0, 7.0]);
        e.reset();
        assert_eq!(e.update(&[vec![5.0, 5.0], vec![1.0, 1.0]]), vec![5.0, 5.0]);
    }
}
