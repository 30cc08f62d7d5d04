//! Box-plot statistics (the paper's Fig. 4 and 5: "each box bounds the 25th
//! to 75th percentile of the data with the 50th percentile as a line in
//! between"; whiskers reach the most extreme point within 1.5 box lengths).
//!
//! Quartiles are the linear interpolation between order statistics
//! (Hyndman & Fan's type 7, the default of R's `quantile` and NumPy's
//! `percentile`): for sorted x_0 … x_{n−1}, q(p) = x_⌊h⌋ + (h − ⌊h⌋)
//! (x_⌊h⌋+1 − x_⌊h⌋) with h = (n − 1) p.

use serde::{Deserialize, Serialize};

/// Tukey's box of a sample.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct BoxStats {
    /// Sample size.
    pub n: usize,
    pub min: f64,
    /// 25th percentile.
    pub q1: f64,
    pub median: f64,
    /// 75th percentile.
    pub q3: f64,
    pub max: f64,
    /// The smallest sample ≥ q1 − 1.5 (q3 − q1).
    pub whisker_low: f64,
    /// The largest sample ≤ q3 + 1.5 (q3 − q1).
    pub whisker_high: f64,
    /// The samples outside the whiskers, ascending.
    pub outliers: Vec<f64>,
}

/// The p-quantile (0 ≤ p ≤ 1) of an ascending, non-empty, finite sample
/// (type 7 interpolation, module documentation).
pub fn quantile_sorted(sorted: &[f64], p: f64) -> f64 {
    let n = sorted.len();
    debug_assert!(n > 0);
    let h = (n - 1) as f64 * p.clamp(0.0, 1.0);
    let lo = h.floor() as usize;
    let hi = (lo + 1).min(n - 1);
    sorted[lo] + (h - lo as f64) * (sorted[hi] - sorted[lo])
}

/// The median of a sample (NaN-free values only; `None` if empty).
pub fn median(values: &[f64]) -> Option<f64> {
    let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f64::total_cmp);
    Some(quantile_sorted(&v, 0.5))
}

impl BoxStats {
    /// The box of the finite values of `values` (`None` if there are none).
    pub fn of(values: &[f64]) -> Option<Self> {
        let mut v: Vec<f64> = values.iter().copied().filter(|x| x.is_finite()).collect();
        if v.is_empty() {
            return None;
        }
        v.sort_by(f64::total_cmp);
        let q1 = quantile_sorted(&v, 0.25);
        let median = quantile_sorted(&v, 0.5);
        let q3 = quantile_sorted(&v, 0.75);
        let reach = 1.5 * (q3 - q1);
        let (lo_fence, hi_fence) = (q1 - reach, q3 + reach);
        let inside = v
            .iter()
            .copied()
            .filter(|&x| x >= lo_fence && x <= hi_fence);
        // The quartiles lie within the data's range, so at least the samples
        // nearest the median are inside the fences.
        let whisker_low = inside.clone().fold(f64::INFINITY, f64::min);
        let whisker_high = inside.fold(f64::NEG_INFINITY, f64::max);
        let outliers = v
            .iter()
            .copied()
            .filter(|&x| x < lo_fence || x > hi_fence)
            .collect();
        Some(Self {
            n: v.len(),
            min: v[0],
            q1,
            median,
            q3,
            max: v[v.len() - 1],
            whisker_low,
            whisker_high,
            outliers,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64) -> bool {
        (a - b).abs() < 1e-12
    }

    // Reference: quartiles computed by hand with h = (n − 1) p:
    // [1, 2, 3, 4]: q1 at h = 0.75 → 1.75, median at 1.5 → 2.5, q3 at
    // 2.25 → 3.25 (NumPy's percentile gives the same). No outliers.
    #[test]
    fn quartiles_of_four_points() {
        let b = BoxStats::of(&[4.0, 1.0, 3.0, 2.0]).unwrap();
        assert_eq!(b.n, 4);
        assert!(close(b.q1, 1.75) && close(b.median, 2.5) && close(b.q3, 3.25));
        assert!(close(b.whisker_low, 1.0) && close(b.whisker_high, 4.0));
        assert!(b.outliers.is_empty());
        assert!(close(b.min, 1.0) && close(b.max, 4.0));
    }

    // Reference, by hand: [1, 2, 3, 4, 5, 100]: q1 at h = 1.25 → 2.25,
    // median at 2.5 → 3.5, q3 at 3.75 → 4.75; IQR 2.5, fences −1.5 and 8.5,
    // so the whiskers end at 1 and 5 and 100 is an outlier.
    #[test]
    fn an_outlier_beyond_one_and_a_half_box_lengths() {
        let b = BoxStats::of(&[5.0, 100.0, 1.0, 3.0, 2.0, 4.0]).unwrap();
        assert!(close(b.q1, 2.25) && close(b.median, 3.5) && close(b.q3, 4.75));
        assert!(close(b.whisker_low, 1.0) && close(b.whisker_high, 5.0));
        assert_eq!(b.outliers, vec![100.0]);
        assert!(close(b.max, 100.0));
    }

    // Reference, by hand: odd n = 5, [10, 0, 20, 30, 40] sorted
    // [0, 10, 20, 30, 40]: q1 at h = 1 → 10, median 20, q3 at h = 3 → 30.
    // A low outlier: [−100, 0, 1, 2, 3]: q1 = 0, q3 = 2, fences −3 and 5.
    #[test]
    fn odd_sample_and_a_low_outlier() {
        let b = BoxStats::of(&[10.0, 0.0, 20.0, 30.0, 40.0]).unwrap();
        assert!(close(b.q1, 10.0) && close(b.median, 20.0) && close(b.q3, 30.0));
        let b = BoxStats::of(&[3.0, -100.0, 0.0, 1.0, 2.0]).unwrap();
        assert!(close(b.q1, 0.0) && close(b.median, 1.0) && close(b.q3, 2.0));
        assert!(close(b.whisker_low, 0.0) && close(b.whisker_high, 3.0));
        assert_eq!(b.outliers, vec![-100.0]);
    }

    // Limit cases: one point is its own box; non-finite values are ignored;
    // nothing finite gives no box.
    #[test]
    fn degenerate_samples() {
        let b = BoxStats::of(&[7.0]).unwrap();
        assert!(close(b.q1, 7.0) && close(b.q3, 7.0) && close(b.whisker_high, 7.0));
        let b = BoxStats::of(&[f64::NAN, 2.0, 4.0]).unwrap();
        assert_eq!(b.n, 2);
        assert!(close(b.median, 3.0));
        assert!(BoxStats::of(&[f64::NAN]).is_none());
        assert_eq!(median(&[]), None);
        assert_eq!(median(&[3.0, 1.0, 2.0]), Some(2.0));
    }
}
