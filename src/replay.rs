//! A fixed-capacity ring replay buffer with uniform sampling from its own stream, storing its
//! transitions in the learner's precision `F` (the environments hand them over in f64; each
//! value is rounded to `F` once, when it is stored).

use serde::{Deserialize, Serialize};

use crate::nn::{extend_short, Float};
use crate::rng::Stream;

/// Transitions stored one record after another, each record `[obs, next_obs, action, reward,
/// terminal]` (`2 · obs_dim + action_width + 2` floats), so that a sampled transition is one or two
/// cache lines of one array instead of five reads from five arrays. `obs_dim` floats per
/// observation, one or more floats per action (IASA's `[a_P, a_I]`, docs/spec.md §12: the action
/// width is fixed by the first push).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(bound = "F: Float")]
pub struct Replay<F: Float = f64> {
    /// Most transitions held (`ddpg.replay_capacity`); the oldest is overwritten beyond it.
    pub capacity: usize,
    /// Floats per stored observation.
    pub obs_dim: usize,
    /// Floats per stored action; 0 until the first push fixes it.
    pub action_width: usize,
    /// Next slot to write once the buffer is full.
    pub cursor: usize,
    /// The records, slot after slot: the observation before the step, the observation after it
    /// (before any episode reset), the executed actor-space action in [-1, 1], the variant's
    /// reward (envelope penalty included, before `ddpg.reward_scale`) and the terminal flag (1
    /// where the target must not bootstrap: the envelope ended the episode; else 0).
    pub records: Vec<F>,
}

/// A sampled minibatch, laid out for the networks (`obs_dim × batch` column-major).
#[derive(Clone, Debug)]
pub struct Batch<F = f64> {
    /// Transitions in the minibatch (`ddpg.batch_size`).
    pub size: usize,
    /// `obs_dim × size`: each sampled transition's observation, one column per sample.
    pub obs: Vec<F>,
    /// `obs_dim × size`: the observations after the step.
    pub next_obs: Vec<F>,
    /// `action_dim × size`: the executed actions.
    pub action: Vec<F>,
    /// One reward per sample, as stored.
    pub reward: Vec<F>,
    /// One 0/1 terminal flag per sample (1: no bootstrap).
    pub terminal: Vec<F>,
    /// The sampled indices, in draw order (kept to reuse the buffer).
    pub index: Vec<usize>,
}

impl<F> Default for Batch<F> {
    fn default() -> Batch<F> {
        Batch {
            size: 0,
            obs: Vec::new(),
            next_obs: Vec::new(),
            action: Vec::new(),
            reward: Vec::new(),
            terminal: Vec::new(),
            index: Vec::new(),
        }
    }
}

impl<F: Float> Replay<F> {
    /// An empty buffer for `capacity` transitions of `obs_dim`-float observations; nothing is
    /// allocated until transitions arrive.
    pub fn new(capacity: usize, obs_dim: usize) -> Replay<F> {
        Replay { capacity, obs_dim, action_width: 0, cursor: 0, records: vec![] }
    }

    /// Floats per record (0 before the first push).
    fn stride(&self) -> usize {
        if self.action_width == 0 {
            0
        } else {
            2 * self.obs_dim + self.action_width + 2
        }
    }

    /// Transitions held, at most `capacity`.
    pub fn len(&self) -> usize {
        match self.stride() {
            0 => 0,
            w => self.records.len() / w,
        }
    }

    /// Whether nothing has been stored yet.
    pub fn is_empty(&self) -> bool {
        self.records.is_empty()
    }

    /// Floats per stored action (1 before anything is stored).
    pub fn action_dim(&self) -> usize {
        self.action_width.max(1)
    }

    /// Store one transition (given in f64, stored rounded to `F`), overwriting the oldest once
    /// full.
    pub fn push(&mut self, obs: &[f64], action: f64, reward: f64, next_obs: &[f64], terminal: bool) {
        self.push_actions(obs, &[action], reward, next_obs, terminal);
    }

    /// [`Replay::push`] with an action of several floats (IASA's `[a_P, a_I]`); every push to a
    /// buffer has the same width.
    pub fn push_actions(&mut self, obs: &[f64], action: &[f64], reward: f64, next_obs: &[f64], terminal: bool) {
        let d = self.obs_dim;
        if self.action_width == 0 {
            self.action_width = action.len();
        }
        assert_eq!(action.len(), self.action_width, "every push to a replay buffer has the same action width");
        let w = self.stride();
        let term = if terminal { F::ONE } else { F::ZERO };
        let to_f = |v: &f64| F::from_f64(*v);
        let values = obs[..d].iter().chain(&next_obs[..d]).chain(action).map(to_f).chain([F::from_f64(reward), term]);
        if self.len() < self.capacity {
            self.records.extend(values);
        } else {
            let i = self.cursor;
            for (dst, v) in self.records[i * w..(i + 1) * w].iter_mut().zip(values) {
                *dst = v;
            }
            self.cursor = (i + 1) % self.capacity;
        }
    }

    /// Draw `size` indices uniformly (with replacement) and gather them into `out`.
    pub fn sample(&self, size: usize, rng: &mut Stream, out: &mut Batch<F>) {
        let d = self.obs_dim;
        let k = self.action_dim();
        let w = self.stride();
        out.size = size;
        out.obs.clear();
        out.next_obs.clear();
        out.action.clear();
        out.reward.clear();
        out.terminal.clear();
        // Every index first (the same draws in the same order), then the copies: the random reads
        // of a large buffer then overlap instead of waiting behind the stream's block refills.
        out.index.clear();
        out.index.extend((0..size).map(|_| rng.below(self.len())));
        for &i in &out.index {
            let r = &self.records[i * w..(i + 1) * w];
            extend_short(&mut out.obs, &r[..d]);
            extend_short(&mut out.next_obs, &r[d..2 * d]);
            extend_short(&mut out.action, &r[2 * d..2 * d + k]);
            out.reward.push(r[2 * d + k]);
            out.terminal.push(r[2 * d + k + 1]);
        }
    }
}
