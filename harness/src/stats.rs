//! Statistics over seeds for the reproduction report: median, interquartile mean (IQM),
//! probability of improvement and stratified-bootstrap percentile intervals — the estimators of
//! Agarwal et al., "Deep RL at the edge of the statistical precipice" (NeurIPS 2021), as their
//! `rliable` library computes them (`aggregate_iqm`, `probability_of_improvement`,
//! `get_interval_estimates`). The resampling draws from the project's ChaCha streams, so a report
//! is bit-reproducible: the same runs give the same intervals on every machine.

use pireward::rng::Stream;
use sha2::{Digest, Sha256};

/// Sorted copy (total order: a NaN sorts last and poisons nothing else).
fn sorted(xs: &[f64]) -> Vec<f64> {
    let mut v = xs.to_vec();
    v.sort_by(f64::total_cmp);
    v
}

/// The median (mean of the two middle values for an even count), as `numpy.median`.
pub fn median(xs: &[f64]) -> Option<f64> {
    if xs.is_empty() {
        return None;
    }
    let v = sorted(xs);
    let n = v.len();
    Some(if n % 2 == 1 { v[n / 2] } else { 0.5 * (v[n / 2 - 1] + v[n / 2]) })
}

/// The `q`-quantile (`0 ≤ q ≤ 1`) by linear interpolation between closest ranks, as
/// `numpy.percentile`'s default; `None` for no values.
pub fn quantile(xs: &[f64], q: f64) -> Option<f64> {
    (!xs.is_empty()).then(|| quantile_sorted(&sorted(xs), q))
}

/// The interquartile mean: the mean of the values left after dropping `⌊n/4⌋` from each end of
/// the sorted sample — `scipy.stats.trim_mean(x, 0.25)`, which is what `rliable`'s
/// `aggregate_iqm` computes. For fewer than four values nothing is dropped.
pub fn iqm(xs: &[f64]) -> Option<f64> {
    if xs.is_empty() {
        return None;
    }
    let v = sorted(xs);
    let cut = v.len() / 4;
    let kept = &v[cut..v.len() - cut];
    Some(kept.iter().sum::<f64>() / kept.len() as f64)
}

/// Which direction of a score is an improvement.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Better {
    /// Larger is better (episodic reward).
    Higher,
    /// Smaller is better (steady-state error, rate peaks).
    Lower,
}

/// The probability that a run drawn from `candidate` improves on a run drawn from `baseline`:
/// the Mann–Whitney U statistic over `n·m`, counting ties as one half. With `Better::Higher` this
/// is `rliable`'s `probability_of_improvement(candidate, baseline)` on one task.
pub fn probability_of_improvement(candidate: &[f64], baseline: &[f64], better: Better) -> Option<f64> {
    if candidate.is_empty() || baseline.is_empty() {
        return None;
    }
    let mut u = 0.0;
    for &x in candidate {
        for &y in baseline {
            let wins = match better {
                Better::Higher => x > y,
                Better::Lower => x < y,
            };
            if wins {
                u += 1.0;
            } else if x == y {
                u += 0.5;
            }
        }
    }
    Some(u / (candidate.len() * baseline.len()) as f64)
}

/// A point estimate with its bootstrap percentile interval.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Interval {
    pub estimate: f64,
    pub lo: f64,
    pub hi: f64,
}

/// The `q`-quantile (`0 ≤ q ≤ 1`) of sorted values by linear interpolation between closest
/// ranks, `numpy.percentile`'s default.
fn quantile_sorted(v: &[f64], q: f64) -> f64 {
    let pos = q * (v.len() - 1) as f64;
    let lo = pos.floor() as usize;
    let hi = (lo + 1).min(v.len() - 1);
    let t = pos - lo as f64;
    v[lo] + (v[hi] - v[lo]) * t
}

/// The stream of one reported interval, derived from its label (e.g. `"acc/pi1/final/sse/iqm"`)
/// so that adding or removing a cell never moves another cell's interval.
pub fn stream_for(label: &str) -> Stream {
    let digest = Sha256::digest(label.as_bytes());
    let mut id = [0u8; 8];
    id.copy_from_slice(&digest[..8]);
    Stream::new(0, u64::from_le_bytes(id))
}

/// Stratified bootstrap: each of `samples` (a stratum — one task's runs, or one of the two
/// methods compared) is resampled with replacement to its own size, independently of the
/// others, `reps` times; `stat` is evaluated on the original and on every resample; the
/// interval is the central `level` percentile range of the resampled statistics. This is
/// `rliable`'s `get_interval_estimates` with `StratifiedIndependentBootstrap` and the percentile
/// method. Returns `None` if a stratum is empty or `reps` is zero.
pub fn bootstrap(
    samples: &[&[f64]],
    stat: &dyn Fn(&[Vec<f64>]) -> f64,
    reps: usize,
    level: f64,
    stream: &mut Stream,
) -> Option<Interval> {
    if reps == 0 || samples.is_empty() || samples.iter().any(|s| s.is_empty()) {
        return None;
    }
    let original: Vec<Vec<f64>> = samples.iter().map(|s| s.to_vec()).collect();
    let estimate = stat(&original);
    let mut draw: Vec<Vec<f64>> = original.clone();
    let mut stats = Vec::with_capacity(reps);
    for _ in 0..reps {
        for (d, s) in draw.iter_mut().zip(samples) {
            for slot in d.iter_mut() {
                *slot = s[stream.below(s.len())];
            }
        }
        stats.push(stat(&draw));
    }
    stats.sort_by(f64::total_cmp);
    let tail = 0.5 * (1.0 - level);
    Some(Interval { estimate, lo: quantile_sorted(&stats, tail), hi: quantile_sorted(&stats, 1.0 - tail) })
}

/// Bootstrap interval of one sample's statistic (`median`, `iqm`, …).
pub fn interval_of(xs: &[f64], stat: fn(&[f64]) -> Option<f64>, reps: usize, label: &str) -> Option<Interval> {
    let f = |s: &[Vec<f64>]| stat(&s[0]).unwrap_or(f64::NAN);
    bootstrap(&[xs], &f, reps, 0.95, &mut stream_for(label))
}

/// Bootstrap interval of the probability of improvement of `candidate` over `baseline`, both
/// resampled independently.
pub fn improvement_interval(
    candidate: &[f64],
    baseline: &[f64],
    better: Better,
    reps: usize,
    label: &str,
) -> Option<Interval> {
    let f = |s: &[Vec<f64>]| probability_of_improvement(&s[0], &s[1], better).unwrap_or(f64::NAN);
    bootstrap(&[candidate, baseline], &f, reps, 0.95, &mut stream_for(label))
}

/// What an interval of a probability of improvement says about "the candidate is better".
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Direction {
    /// The whole interval lies above 0.5.
    Better,
    /// The whole interval lies below 0.5.
    Worse,
    /// The interval contains 0.5.
    Undecided,
}

pub fn direction(i: &Interval) -> Direction {
    if i.lo > 0.5 {
        Direction::Better
    } else if i.hi < 0.5 {
        Direction::Worse
    } else {
        Direction::Undecided
    }
}

/// A rough count of seeds per method at which an undecided interval would be expected to clear
/// 0.5, assuming its half-width shrinks as `1/√n` around the same estimate:
/// `n·(half-width / |estimate − 0.5|)²`, rounded up. `None` when the estimate is 0.5 itself (no
/// number of seeds separates a tie).
pub fn seeds_needed(n: usize, i: &Interval) -> Option<usize> {
    let distance = (i.estimate - 0.5).abs();
    if distance < 1e-12 || !distance.is_finite() {
        return None;
    }
    let half = 0.5 * (i.hi - i.lo);
    let ratio = half / distance;
    Some(((n as f64) * ratio * ratio - 1e-9).ceil().max(n as f64) as usize)
}

#[cfg(test)]
mod tests {
    use super::*;

    // Reference values computed with rliable 1.2.0 (scipy 1.17.1, numpy 2.4.6) in a Python venv:
    //
    //   import numpy as np
    //   from rliable import metrics
    //   x = np.array([0.27, 3.1e-3, 1.9, 0.41, 7.3e-3, 12.0, 0.052, 0.88, 0.31, 2.2e-2, 4.4])
    //   y = np.array([0.96, 0.034, 4.4, 1.3, 0.46, 0.028, 9.3, 0.19, 0.43, 2.0])
    //   print(repr(metrics.aggregate_iqm(x.reshape(-1, 1))))       # runs x tasks
    //   print(repr(metrics.aggregate_iqm(y.reshape(-1, 1))))
    //   print(repr(metrics.probability_of_improvement(x.reshape(-1, 1), y.reshape(-1, 1))))
    //   print(repr(metrics.probability_of_improvement(-x.reshape(-1, 1), -y.reshape(-1, 1))))
    //
    // output:
    //   np.float64(0.5491428571428572)
    //   np.float64(0.89)
    //   np.float64(0.37727272727272726)
    //   np.float64(0.6227272727272727)
    const X: [f64; 11] = [0.27, 3.1e-3, 1.9, 0.41, 7.3e-3, 12.0, 0.052, 0.88, 0.31, 2.2e-2, 4.4];
    const Y: [f64; 10] = [0.96, 0.034, 4.4, 1.3, 0.46, 0.028, 9.3, 0.19, 0.43, 2.0];

    #[track_caller]
    fn close(got: f64, want: f64) {
        assert!((got - want).abs() <= 1e-14 * want.abs().max(1.0), "got {got:e}, want {want:e}");
    }

    #[test]
    fn point_estimates_match_rliable() {
        close(iqm(&X).unwrap(), 0.5491428571428572);
        close(iqm(&Y).unwrap(), 0.89);
        close(probability_of_improvement(&X, &Y, Better::Higher).unwrap(), 0.37727272727272726);
        close(probability_of_improvement(&X, &Y, Better::Lower).unwrap(), 0.6227272727272727);
    }

    #[test]
    fn median_and_iqm_small_samples() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), Some(2.0));
        assert_eq!(median(&[4.0, 1.0, 2.0, 3.0]), Some(2.5));
        assert_eq!(median(&[]), None);
        // n < 4 drops nothing; n = 4..7 drops one from each end; n = 8 drops two.
        assert_eq!(iqm(&[1.0, 2.0, 9.0]), Some(4.0));
        assert_eq!(iqm(&[100.0, 1.0, 2.0, -50.0]), Some(1.5));
        assert_eq!(iqm(&[1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, 800.0]), Some(4.5));
    }

    #[test]
    fn improvement_counts_ties_as_half() {
        assert_eq!(probability_of_improvement(&[1.0], &[1.0], Better::Lower), Some(0.5));
        assert_eq!(probability_of_improvement(&[1.0, 3.0], &[2.0], Better::Lower), Some(0.5));
        assert_eq!(probability_of_improvement(&[0.1, 0.2], &[1.0, 2.0], Better::Lower), Some(1.0));
        assert_eq!(probability_of_improvement(&[0.1, 0.2], &[1.0, 2.0], Better::Higher), Some(0.0));
    }

    #[test]
    fn bootstrap_is_reproducible_and_contains_its_estimate() {
        let a = interval_of(&X, iqm, 2000, "test/x/iqm").unwrap();
        let b = interval_of(&X, iqm, 2000, "test/x/iqm").unwrap();
        assert_eq!(a, b);
        assert!(a.lo <= a.estimate && a.estimate <= a.hi, "{a:?}");
        let c = interval_of(&X, iqm, 2000, "test/x/other").unwrap();
        assert_ne!(a.lo.to_bits(), c.lo.to_bits(), "another label draws another stream");
    }

    fn normal_sample(stream: &mut Stream, n: usize, mean: f64) -> Vec<f64> {
        (0..n).map(|_| mean + stream.normal()).collect()
    }

    /// Coverage on synthetic data: 95 % percentile intervals of the IQM of 10 draws from N(0, 1)
    /// (whose population IQM is 0) contain 0 in roughly 95 % of trials. The percentile bootstrap
    /// under-covers a little at n = 10, so the accepted band is 0.85–0.99.
    #[test]
    fn iqm_interval_coverage() {
        let mut data = Stream::new(7, 1);
        let trials = 300;
        let mut covered = 0;
        for t in 0..trials {
            let xs = normal_sample(&mut data, 10, 0.0);
            let i = interval_of(&xs, iqm, 500, &format!("coverage/iqm/{t}")).unwrap();
            covered += usize::from(i.lo <= 0.0 && 0.0 <= i.hi);
        }
        let rate = covered as f64 / trials as f64;
        assert!((0.85..=0.99).contains(&rate), "coverage {rate}");
    }

    /// Coverage of the probability-of-improvement interval: X ~ N(0.5, 1), Y ~ N(0, 1), so
    /// P(X > Y) = Φ(0.5/√2) = 0.638163; 10 runs each.
    #[test]
    fn improvement_interval_coverage() {
        let truth = 0.638163;
        let mut data = Stream::new(11, 2);
        let trials = 300;
        let mut covered = 0;
        for t in 0..trials {
            let xs = normal_sample(&mut data, 10, 0.5);
            let ys = normal_sample(&mut data, 10, 0.0);
            let i = improvement_interval(&xs, &ys, Better::Higher, 500, &format!("coverage/poi/{t}")).unwrap();
            covered += usize::from(i.lo <= truth && truth <= i.hi);
        }
        let rate = covered as f64 / trials as f64;
        assert!((0.85..=0.99).contains(&rate), "coverage {rate}");
    }

    #[test]
    fn direction_and_seeds_needed() {
        let i = Interval { estimate: 0.6, lo: 0.4, hi: 0.8 };
        assert_eq!(direction(&i), Direction::Undecided);
        // half-width 0.2 at distance 0.1: (0.2/0.1)² = 4 times the seeds.
        assert_eq!(seeds_needed(10, &i), Some(40));
        assert_eq!(direction(&Interval { estimate: 0.8, lo: 0.6, hi: 0.9 }), Direction::Better);
        assert_eq!(direction(&Interval { estimate: 0.2, lo: 0.1, hi: 0.4 }), Direction::Worse);
        assert_eq!(seeds_needed(10, &Interval { estimate: 0.5, lo: 0.3, hi: 0.7 }), None);
    }
}
