//! A fixed-capacity ring replay buffer with uniform sampling from its own stream, storing its
//! transitions in the learner's precision `F` (the environments hand them over in f64; each
//! value is rounded to `F` once, when it is stored).

use serde::{Deserialize, Serialize};

use crate::nn::{extend_short, Float};
use crate::rng::Stream;

/// Transitions stored column by column; `obs_dim` floats per observation, one or more floats
/// per action (IASA's `[a_P, a_I]`, docs/spec.md §12: the action width is fixed by the first push).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(bound = "F: Float")]
pub struct Replay<F: Float = f64> {
    /// Most transitions held (`ddpg.replay_capacity`); the oldest is overwritten beyond it.
    pub capacity: usize,
    /// Floats per stored observation.
    pub obs_dim: usize,
    /// Next slot to write once the buffer is full.
    pub cursor: usize,
    /// The observations before each step, `obs_dim` per transition, slot after slot.
    pub obs: Vec<F>,
    /// The observations after each step (before any episode reset), laid out as `obs`.
    pub next_obs: Vec<F>,
    /// The executed actor-space actions in [-1, 1], [`Replay::action_dim`] per transition.
    pub action: Vec<F>,
    /// The variant's reward per transition, envelope penalty included, before
    /// `ddpg.reward_scale`.
    pub reward: Vec<F>,
    /// 1 where the target must not bootstrap (the envelope ended the episode), else 0.
    pub terminal: Vec<F>,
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
        Replay {
            capacity,
            obs_dim,
            cursor: 0,
            obs: vec![],
            next_obs: vec![],
            action: vec![],
            reward: vec![],
            terminal: vec![],
        }
    }

    /// Transitions held, at most `capacity`.
    pub fn len(&self) -> usize {
        self.reward.len()
    }

    /// Whether nothing has been stored yet.
    pub fn is_empty(&self) -> bool {
        self.reward.is_empty()
    }

    /// Floats per stored action (1 before anything is stored).
    pub fn action_dim(&self) -> usize {
        if self.reward.is_empty() {
            1
        } else {
            self.action.len() / self.reward.len()
        }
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
        let k = action.len();
        let term = if terminal { F::ONE } else { F::ZERO };
        let reward = F::from_f64(reward);
        let to_f = |v: &f64| F::from_f64(*v);
        if self.len() < self.capacity {
            self.obs.extend(obs[..d].iter().map(to_f));
            self.next_obs.extend(next_obs[..d].iter().map(to_f));
            self.action.extend(action.iter().map(to_f));
            self.reward.push(reward);
            self.terminal.push(term);
        } else {
            let i = self.cursor;
            for (dst, v) in self.obs[i * d..(i + 1) * d].iter_mut().zip(&obs[..d]) {
                *dst = to_f(v);
            }
            for (dst, v) in self.next_obs[i * d..(i + 1) * d].iter_mut().zip(&next_obs[..d]) {
                *dst = to_f(v);
            }
            for (dst, v) in self.action[i * k..(i + 1) * k].iter_mut().zip(action) {
                *dst = to_f(v);
            }
            self.reward[i] = reward;
            self.terminal[i] = term;
            self.cursor = (i + 1) % self.capacity;
        }
    }

    /// Draw `size` indices uniformly (with replacement) and gather them into `out`.
    pub fn sample(&self, size: usize, rng: &mut Stream, out: &mut Batch<F>) {
        let d = self.obs_dim;
        let k = self.action_dim();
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
            extend_short(&mut out.obs, &self.obs[i * d..(i + 1) * d]);
            extend_short(&mut out.next_obs, &self.next_obs[i * d..(i + 1) * d]);
            extend_short(&mut out.action, &self.action[i * k..(i + 1) * k]);
            out.reward.push(self.reward[i]);
            out.terminal.push(self.terminal[i]);
        }
    }
}
