//! The learner: DDPG (Lillicrap et al. 2016) with optional TD3 additions (Fujimoto et al. 2018).
//! It owns the networks, their targets, the optimisers and the replay buffer, and turns one
//! sampled minibatch into one gradient update. It knows nothing of environments or processes.

use serde::{Deserialize, Serialize};

use crate::adam::{clip_grad_norm, Adam};
use crate::config::{DdpgConfig, LearnerKind};
use crate::error::{Error, Result};
use crate::nn::{Mlp, OutputActivation};
use crate::replay::{Batch, Replay};
use crate::rng::{
    Stream, STREAM_ACTOR_INIT, STREAM_CRITIC2_INIT, STREAM_CRITIC_INIT, STREAM_REPLAY, STREAM_TD3_TARGET,
};

/// A critic with its target copy and optimiser.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Critic {
    pub net: Mlp,
    pub target: Mlp,
    pub opt: Adam,
}

/// Everything the learner is: networks, targets, moments, replay and its stream.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct Learner {
    pub cfg: DdpgConfig,
    pub obs_dim: usize,
    pub actor: Mlp,
    pub actor_target: Mlp,
    pub actor_opt: Adam,
    pub critic: Critic,
    /// TD3's second critic.
    pub critic2: Option<Critic>,
    pub replay: Replay,
    pub replay_rng: Stream,
    pub td3_rng: Stream,
    /// Gradient updates taken.
    pub updates: u64,
    #[serde(skip)]
    batch: Batch,
}

/// Losses of one update, for progress reports.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct UpdateStats {
    pub critic_loss: f64,
    /// `None` when TD3 delayed the actor update.
    pub actor_loss: Option<f64>,
}

/// `[obs; a]` per sample: `(d + 1) × batch` column-major.
fn concat_obs_action(obs: &[f64], action: &[f64], d: usize) -> Vec<f64> {
    let batch = action.len();
    let mut x = Vec::with_capacity((d + 1) * batch);
    for s in 0..batch {
        x.extend_from_slice(&obs[s * d..(s + 1) * d]);
        x.push(action[s]);
    }
    x
}

fn check_finite(what: &str, v: &[f64], round: u64) -> Result<()> {
    if v.iter().all(|x| x.is_finite()) {
        Ok(())
    } else {
        Err(Error::NonFinite { round, what: what.to_string() })
    }
}

impl Critic {
    fn new(sizes: Vec<usize>, rng: &mut Stream) -> Critic {
        let net = Mlp::new(sizes, OutputActivation::Identity, rng);
        Critic { target: net.clone(), opt: Adam::new(net.params.len()), net }
    }

    /// One regression step of `Q(s, a)` towards `y`; returns the mean squared error.
    fn regress(&mut self, x: &[f64], y: &[f64], lr: f64, clip: f64, round: u64, name: &str) -> Result<f64> {
        let batch = y.len();
        let tape = self.net.forward(x, batch);
        let q = tape.output();
        let mut loss = 0.0;
        let mut dq = vec![0.0; batch];
        for s in 0..batch {
            let diff = q[s] - y[s];
            loss += diff * diff;
            dq[s] = 2.0 * diff / batch as f64;
        }
        loss /= batch as f64;
        if !loss.is_finite() {
            return Err(Error::NonFinite { round, what: format!("{name} loss") });
        }
        let mut grad = vec![0.0; self.net.params.len()];
        self.net.backward(&tape, &dq, Some(&mut grad), false);
        clip_grad_norm(&mut grad, clip);
        self.opt.step(&mut self.net.params, &grad, lr);
        check_finite(&format!("{name} parameters"), self.net.params.as_slice(), round)?;
        Ok(loss)
    }
}

impl Learner {
    /// Fresh networks from the run seed's init streams.
    pub fn new(cfg: &DdpgConfig, obs_dim: usize, seed: u64) -> Learner {
        let mut actor_sizes = vec![obs_dim];
        actor_sizes.extend(&cfg.hidden);
        actor_sizes.push(1);
        let mut critic_sizes = vec![obs_dim + 1];
        critic_sizes.extend(&cfg.hidden);
        critic_sizes.push(1);
        let actor = Mlp::new(actor_sizes, OutputActivation::Tanh, &mut Stream::new(seed, STREAM_ACTOR_INIT));
        let critic = Critic::new(critic_sizes.clone(), &mut Stream::new(seed, STREAM_CRITIC_INIT));
        let critic2 = match cfg.learner {
            LearnerKind::Ddpg => None,
            LearnerKind::Td3 => Some(Critic::new(critic_sizes, &mut Stream::new(seed, STREAM_CRITIC2_INIT))),
        };
        Learner {
            cfg: cfg.clone(),
            obs_dim,
            actor_target: actor.clone(),
            actor_opt: Adam::new(actor.params.len()),
            actor,
            critic,
            critic2,
            replay: Replay::new(cfg.replay_capacity, obs_dim),
            replay_rng: Stream::new(seed, STREAM_REPLAY),
            td3_rng: Stream::new(seed, STREAM_TD3_TARGET),
            updates: 0,
            batch: Batch::default(),
        }
    }

    /// Whether the buffer holds enough transitions for one minibatch.
    pub fn can_update(&self) -> bool {
        self.replay.len() >= self.cfg.batch_size
    }

    /// One gradient update on a fresh minibatch. `round` only labels errors.
    pub fn update(&mut self, actor_lr: f64, critic_lr: f64, round: u64) -> Result<UpdateStats> {
        let d = self.obs_dim;
        let cfg = self.cfg.clone();
        let mut batch = std::mem::take(&mut self.batch);
        self.replay.sample(cfg.batch_size, &mut self.replay_rng, &mut batch);
        let n = batch.size;

        // Critic target y = scale·r + γ·(1 − terminal)·Q'(s', μ'(s')); time-limit truncations
        // are not terminal, so they bootstrap (SPEC section 1).
        let mut a_next = self.actor_target.forward(&batch.next_obs, n).output().to_vec();
        if cfg.learner == LearnerKind::Td3 {
            for a in &mut a_next {
                let eps = (cfg.td3_target_noise * self.td3_rng.normal()).clamp(-cfg.td3_noise_clip, cfg.td3_noise_clip);
                *a = (*a + eps).clamp(-1.0, 1.0);
            }
        }
        let x_next = concat_obs_action(&batch.next_obs, &a_next, d);
        let mut q_next = self.critic.target.forward(&x_next, n).output().to_vec();
        if let Some(c2) = &self.critic2 {
            let q2 = c2.target.forward(&x_next, n);
            for (q, &q2) in q_next.iter_mut().zip(q2.output()) {
                *q = q.min(q2);
            }
        }
        let y: Vec<f64> = (0..n)
            .map(|s| cfg.reward_scale * batch.reward[s] + cfg.gamma * (1.0 - batch.terminal[s]) * q_next[s])
            .collect();

        let x = concat_obs_action(&batch.obs, &batch.action, d);
        let critic_loss = self.critic.regress(&x, &y, critic_lr, cfg.grad_clip_norm, round, "critic")?;
        if let Some(c2) = &mut self.critic2 {
            c2.regress(&x, &y, critic_lr, cfg.grad_clip_norm, round, "second critic")?;
        }
        self.updates += 1;

        let actor_due = cfg.learner == LearnerKind::Ddpg || self.updates.is_multiple_of(cfg.td3_policy_delay);
        let mut actor_loss = None;
        if actor_due {
            // Deterministic policy gradient: ∇θ −mean Q(s, μθ(s)).
            let tape_a = self.actor.forward(&batch.obs, n);
            let x_pi = concat_obs_action(&batch.obs, tape_a.output(), d);
            let tape_q = self.critic.net.forward(&x_pi, n);
            let loss = -tape_q.output().iter().sum::<f64>() / n as f64;
            if !loss.is_finite() {
                return Err(Error::NonFinite { round, what: "actor loss".into() });
            }
            let dq = vec![-1.0 / n as f64; n];
            let dx = self.critic.net.backward(&tape_q, &dq, None, true).expect("input gradient requested");
            let da: Vec<f64> = (0..n).map(|s| dx[s * (d + 1) + d]).collect();
            let mut grad = vec![0.0; self.actor.params.len()];
            self.actor.backward(&tape_a, &da, Some(&mut grad), false);
            clip_grad_norm(&mut grad, cfg.grad_clip_norm);
            self.actor_opt.step(&mut self.actor.params, &grad, actor_lr);
            check_finite("actor parameters", self.actor.params.as_slice(), round)?;
            actor_loss = Some(loss);

            let tau = cfg.tau_polyak;
            self.actor_target.polyak_from(&self.actor, tau);
            self.critic.target.polyak_from(&self.critic.net, tau);
            if let Some(c2) = &mut self.critic2 {
                c2.target.polyak_from(&c2.net, tau);
            }
        }
        self.batch = batch;
        Ok(UpdateStats { critic_loss, actor_loss })
    }

    /// The parameter vectors in digest order: actor, critic, actor target, critic target, then
    /// (TD3 only) second critic and its target.
    pub fn param_vectors(&self) -> Vec<&[f64]> {
        let mut v = vec![
            self.actor.params.as_slice(),
            self.critic.net.params.as_slice(),
            self.actor_target.params.as_slice(),
            self.critic.target.params.as_slice(),
        ];
        if let Some(c2) = &self.critic2 {
            v.push(c2.net.params.as_slice());
            v.push(c2.target.params.as_slice());
        }
        v
    }
}
