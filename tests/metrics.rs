//! The metrics of docs/spec.md §5 on a hand-made trajectory, and the two fluctuation metrics
//! (issue 13) on the optimal baselines, where they tell `abs` from `qua` and `rate_peak` cannot.

use pireward::{optimal, Env, EnvKind, Metrics, RewardKind, Trajectory};

use crate::common::config;

/// ACC (T = 600, so the tail and the transient are 60 steps each) with states whose error is
/// known and a hand-picked rate sequence.
#[test]
fn every_metric_on_a_hand_made_trajectory() {
    let cfg = config(EnvKind::Acc);
    let env = Env::from_config(&cfg).unwrap();
    let t = env.horizon;
    assert_eq!(t, 600);
    // Error 1 m in every state except the last 60, which carry 0.5 m, and the final one 0.25 m.
    let mut states = vec![[0.0; 6]; t + 1];
    for (i, s) in states.iter_mut().enumerate() {
        s[0] = if i == t {
            0.25
        } else if i > t - 60 {
            0.5
        } else {
            1.0
        };
        assert_eq!(env.error(s), s[0], "ACC's error is the first state component");
    }
    // The rate: 5 at step 0 (the transient's jerk), −2 at step 59 (still the transient), then a
    // square wave ±0.5 from step 60 on with one spike of −3 at step 300.
    let mut rates: Vec<f64> = (0..t)
        .map(|i| {
            if i < 60 {
                0.0
            } else if i % 2 == 0 {
                0.5
            } else {
                -0.5
            }
        })
        .collect();
    rates[0] = 5.0;
    rates[59] = -2.0;
    rates[300] = -3.0;
    let traj = Trajectory {
        states,
        actions: vec![0.0; t],
        rates: rates.clone(),
        base_costs: vec![0.01; t],
        rewards: vec![-0.02; t],
    };
    let m = traj.metrics(&env);
    assert_eq!(m.steady_state_error, 0.25);
    // The last 60 states: 59 of 0.5 and the final 0.25.
    assert!((m.steady_state_error_tail - (59.0 * 0.5 + 0.25) / 60.0).abs() < 1e-15);
    assert!((m.episodic_reward - -6.0).abs() < 1e-12);
    assert!((m.training_return - -12.0).abs() < 1e-12);
    assert_eq!(m.rate_peak, 5.0);
    // After the transient (t ≥ 60) the largest |rate| is the spike, not the first step.
    assert_eq!(m.rate_peak_after_transient, 3.0);
    // Total variation by hand: 5→0 (5), 0→−2 (2), −2→0.5 (2.5), then 539 jumps of 1 between
    // t = 60 and 599, except around the spike at 300: 0.5 (t=299, odd: −0.5) → −3 → −0.5 (t=301)
    // replaces two jumps of 1 by 2.5 + 2.5.
    let by_hand = 5.0 + 2.0 + 2.5 + 539.0 - 2.0 + 5.0;
    assert!((m.rate_total_variation - by_hand).abs() < 1e-9, "{}", m.rate_total_variation);
    let sq: f64 = rates.iter().map(|r| r * r).sum();
    assert!((m.rate_rms - (sq / t as f64).sqrt()).abs() < 1e-15);

    // The names, the values and their inverse agree, and the curve digest keeps to the first six.
    assert_eq!(Metrics::NAMES.len(), Metrics::COUNT);
    assert_eq!(Metrics::from_values(m.values()), m);
    assert_eq!(Metrics::NAMES[Metrics::DIGESTED..], ["rate_peak_after_transient", "rate_total_variation"]);
    assert_eq!(m.digested_values()[..], m.values()[..Metrics::DIGESTED]);
}

/// The digest hashes the original six metrics only: changing a later one leaves it unchanged,
/// changing one of the six moves it.
#[test]
fn curve_digest_ignores_the_later_metrics() {
    use pireward::train::{curve_digest, CurvePoint};
    let m = Metrics::from_values([0.1, 0.2, -3.0, -4.0, 5.0, 0.6, 0.7, 8.0]);
    let point = |m: Metrics| vec![CurvePoint { episode: 10, env_steps: 6000, metrics: m }];
    let d = curve_digest(&point(m));
    let mut later = m;
    later.rate_total_variation = 9.0;
    later.rate_peak_after_transient = f64::NAN;
    assert_eq!(curve_digest(&point(later)), d);
    let mut early = m;
    early.rate_rms = 0.61;
    assert_ne!(curve_digest(&point(early)), d);
}

/// Measured on the optimal baselines (issue 13): `rate_peak` is 5.000 for both ACC problems (the
/// first step's jerk u_max/τ), so it cannot show abs's fluctuations; the peak after the
/// transient and the total variation can: ACC qua 0.240 vs abs 3.23 (13×) and 7.04 vs 27.3
/// (3.9×); lane qua 0.0123 vs abs 0.317 (26×) and 0.928 vs 3.74 (4.0×).
#[test]
fn fluctuation_metrics_on_the_optimal_baselines() {
    let m = |env: EnvKind, kind: RewardKind| optimal::solve(&config(env), kind).expect("the baseline solves").metrics;
    let close = |got: f64, want: f64, rel: f64| assert!((got - want).abs() <= rel * want.abs(), "{got} vs {want}");
    let (aq, aa) = (m(EnvKind::Acc, RewardKind::Qua), m(EnvKind::Acc, RewardKind::Abs));
    close(aq.rate_peak, 5.0, 1e-6);
    close(aa.rate_peak, 5.0, 1e-6);
    close(aq.rate_peak_after_transient, 0.2397, 1e-3);
    close(aa.rate_peak_after_transient, 3.2326, 1e-3);
    close(aq.rate_total_variation, 7.0367, 1e-3);
    close(aa.rate_total_variation, 27.264, 1e-3);
    let (lq, la) = (m(EnvKind::Lane, RewardKind::Qua), m(EnvKind::Lane, RewardKind::Abs));
    close(lq.rate_peak_after_transient, 0.012275, 1e-3);
    close(la.rate_peak_after_transient, 0.31677, 1e-3);
    close(lq.rate_total_variation, 0.92779, 1e-3);
    close(la.rate_total_variation, 3.7398, 1e-3);
    for (q, a, peak, tv) in [(aq, aa, 13.0, 3.8), (lq, la, 25.0, 4.0)] {
        assert!(a.rate_peak_after_transient >= peak * q.rate_peak_after_transient);
        assert!(a.rate_total_variation >= tv * q.rate_total_variation);
    }
}
