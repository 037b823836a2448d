//! The replay ring against a plain list of transitions: what is stored, what overwrites what, and
//! what a minibatch gathers, for one- and two-float actions and both precisions.

use pireward::nn::Float;
use pireward::replay::{Batch, Replay};
use pireward::rng::Stream;

/// One transition as given to the buffer.
#[derive(Clone)]
struct T {
    obs: Vec<f64>,
    action: Vec<f64>,
    reward: f64,
    next_obs: Vec<f64>,
    terminal: bool,
}

fn transition(rng: &mut Stream, d: usize, k: usize) -> T {
    T {
        obs: (0..d).map(|_| rng.uniform_in(-3.0, 3.0)).collect(),
        action: (0..k).map(|_| rng.uniform_in(-1.0, 1.0)).collect(),
        reward: rng.uniform_in(-20.0, 0.0),
        next_obs: (0..d).map(|_| rng.uniform_in(-3.0, 3.0)).collect(),
        terminal: rng.uniform() < 0.2,
    }
}

/// Push `n` transitions into a ring of `capacity`, keep the reference list the same way (slot
/// `i % capacity` holds push `i`), then check that every minibatch column is its slot's
/// transition rounded to `F`, in draw order, with the draws the stream gives.
fn check<F: Float>(capacity: usize, n: usize, d: usize, k: usize) {
    let mut rng = Stream::new(7, 99);
    let mut replay = Replay::<F>::new(capacity, d);
    let mut slots: Vec<T> = Vec::new();
    for i in 0..n {
        let t = transition(&mut rng, d, k);
        // The buffer reads only the first `d` values of an observation it is handed.
        let padded: Vec<f64> = t.obs.iter().copied().chain([f64::NAN; 3]).collect();
        replay.push_actions(&padded, &t.action, t.reward, &t.next_obs, t.terminal);
        if slots.len() < capacity {
            slots.push(t);
        } else {
            slots[i % capacity] = t;
        }
        assert_eq!(replay.len(), slots.len());
    }
    assert_eq!(replay.action_dim(), k);
    let mut batch = Batch::default();
    let mut draws = Stream::new(3, 4);
    let mut reference = draws.clone();
    for _ in 0..3 {
        replay.sample(17, &mut draws, &mut batch);
        assert_eq!(batch.size, 17);
        for (j, &i) in batch.index.iter().enumerate() {
            assert_eq!(i, reference.below(slots.len()), "the draws are the stream's, in order");
            let t = &slots[i];
            let f = |v: &[f64]| v.iter().map(|x| F::from_f64(*x)).collect::<Vec<F>>();
            assert_eq!(batch.obs[j * d..(j + 1) * d], f(&t.obs)[..], "obs of slot {i}");
            assert_eq!(batch.next_obs[j * d..(j + 1) * d], f(&t.next_obs)[..], "next_obs of slot {i}");
            assert_eq!(batch.action[j * k..(j + 1) * k], f(&t.action)[..], "action of slot {i}");
            assert_eq!(batch.reward[j], F::from_f64(t.reward));
            assert_eq!(batch.terminal[j], if t.terminal { F::ONE } else { F::ZERO });
        }
    }
}

#[test]
fn a_ring_that_has_not_wrapped_holds_every_push() {
    check::<f64>(50, 30, 3, 1);
    check::<f32>(50, 50, 4, 1);
}

#[test]
fn a_full_ring_overwrites_the_oldest_first() {
    check::<f64>(20, 73, 3, 1);
    check::<f32>(20, 41, 4, 1);
    check::<f64>(1, 5, 2, 1);
}

#[test]
fn two_float_actions_are_stored_whole() {
    // IASA's [a_P, a_I] with its longer observation.
    check::<f64>(16, 40, 31, 2);
    check::<f32>(16, 9, 8, 2);
}

#[test]
fn an_empty_buffer_has_nothing_and_one_float_actions() {
    let r = Replay::<f64>::new(10, 3);
    assert!(r.is_empty());
    assert_eq!((r.len(), r.action_dim()), (0, 1));
}
