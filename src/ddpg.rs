//! The learner: DDPG (Lillicrap et al. 2016) with optional TD3 additions (Fujimoto et al. 2018).
//! It owns the networks, their targets, the optimisers and the replay buffer, and turns one
//! sampled minibatch into one gradient update. It knows nothing of environments or processes.
//!
//! The learner is generic over its precision `F` (`ddpg.precision`, docs/spec.md §9.1): networks,
//! targets, Adam moments, the replay's transitions and every step of the update (TD target, losses,
//! gradients, clipping, Polyak averaging) are in `F`, the configuration's f64 constants rounded to
//! `F` where they enter. Losses are reported in f64.

use serde::{Deserialize, Deserializer, Serialize};

use crate::adam::{clip_scale, Adam};
use crate::config::{CriticConfig, CriticLoss, DdpgConfig, LearnerKind, ValueNorm};
use crate::error::{Error, Result};
use crate::nn::{extend_short, BackwardScratch, Float, Mlp, OutputActivation, Tape};
use crate::popart::PopArt;
use crate::replay::{Batch, Replay};
use crate::rng::{
    Stream, STREAM_ACTOR_INIT, STREAM_CRITIC2_INIT, STREAM_CRITIC_INIT, STREAM_REPLAY, STREAM_TD3_TARGET,
};

/// A critic with its target copy and optimiser.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(bound = "F: Float")]
pub struct Critic<F: Float = f64> {
    /// `Q(s, a)`: input `[obs; action]`, one identity output (normalised values under PopArt).
    pub net: Mlp<F>,
    /// The Polyak-averaged copy of `net` (rate `ddpg.tau_polyak`) the TD target is computed with.
    pub target: Mlp<F>,
    /// The optimiser of `net`'s parameters.
    pub opt: Adam<F>,
}

/// Everything the learner is: networks, targets, moments, replay and its stream.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(bound = "F: Float")]
pub struct Learner<F: Float = f64> {
    /// The learner's hyper-parameters; `cfg.precision` is always `F`'s (a checkpoint's encoding
    /// leaves it out, [`crate::config::Precision`], and decoding sets it from `F`).
    #[serde(deserialize_with = "cfg_of::<F, _>")]
    pub cfg: DdpgConfig,
    /// Floats per policy observation: the actor's input size and the critic's before the
    /// action (IASA's appended components included).
    pub obs_dim: usize,
    /// `μ(s)`: tanh outputs in [-1, 1], one per action (IASA's two).
    pub actor: Mlp<F>,
    /// The Polyak-averaged copy of `actor` (rate `ddpg.tau_polyak`) that picks the TD target's
    /// next action.
    pub actor_target: Mlp<F>,
    /// The optimiser of `actor`'s parameters.
    pub actor_opt: Adam<F>,
    /// The critic (TD3's first).
    pub critic: Critic<F>,
    /// TD3's second critic.
    pub critic2: Option<Critic<F>>,
    /// The transitions the minibatches are drawn from (`ddpg.replay_capacity` at most).
    pub replay: Replay<F>,
    /// Draws the minibatches' indices (`rng::STREAM_REPLAY`).
    pub replay_rng: Stream,
    /// Draws TD3's target-policy smoothing noise (`rng::STREAM_TD3_TARGET`; unused by DDPG).
    pub td3_rng: Stream,
    /// Gradient updates taken.
    pub updates: u64,
    /// The critic's loss and value normalisation (`[critic]`, docs/spec.md §8.1 b, c).
    pub critic_cfg: CriticConfig,
    /// PopArt's running target statistics, with `critic.value_norm = "popart"`.
    pub popart: Option<PopArt>,
    #[serde(skip)]
    batch: Batch<F>,
    /// Buffers reused from update to update (no numbers survive an update in them).
    #[serde(skip)]
    scratch: Scratch<F>,
}

/// A learner's `DdpgConfig` from a checkpoint, its precision set from the learner's type.
fn cfg_of<'de, F: Float, D: Deserializer<'de>>(d: D) -> std::result::Result<DdpgConfig, D::Error> {
    let mut cfg = DdpgConfig::deserialize(d)?;
    cfg.precision = F::PRECISION;
    Ok(cfg)
}

/// The working buffers of one update, kept so that an update allocates nothing.
#[derive(Clone, Debug)]
struct Scratch<F: Float> {
    tape_a: Tape<F>,
    tape_q: Tape<F>,
    x: Vec<F>,
    a_next: Vec<F>,
    q_next: Vec<F>,
    y: Vec<F>,
    dq: Vec<F>,
    da: Vec<F>,
    grad: Vec<F>,
    backward: BackwardScratch<F>,
}

impl<F: Float> Default for Scratch<F> {
    fn default() -> Scratch<F> {
        Scratch {
            tape_a: Tape::default(),
            tape_q: Tape::default(),
            x: Vec::new(),
            a_next: Vec::new(),
            q_next: Vec::new(),
            y: Vec::new(),
            dq: Vec::new(),
            da: Vec::new(),
            grad: Vec::new(),
            backward: BackwardScratch::default(),
        }
    }
}

/// Losses of one update, for progress reports.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct UpdateStats {
    /// The first critic's mean loss over the minibatch before its step (squared error or
    /// Huber, [`critic_loss_term`]); in PopArt's normalised units with `critic.value_norm =
    /// "popart"`.
    pub critic_loss: f64,
    /// `None` when TD3 delayed the actor update.
    pub actor_loss: Option<f64>,
}

/// TD3's target-policy smoothing noise: `clip(σ·N(0, 1), −c, c)`, drawn from the learner's own
/// TD3 stream (`rng::STREAM_TD3_TARGET`).
pub fn target_policy_noise(rng: &mut Stream, sigma: f64, clip: f64) -> f64 {
    (sigma * rng.normal()).clamp(-clip, clip)
}

/// One sample's critic loss term for the residual `diff = Q − y`: the squared error, or with
/// `delta` the Huber loss scaled by 2 so that it equals the squared error for `|diff| ≤ δ`:
/// `diff²` there, `δ·(2|diff| − δ)` beyond (docs/spec.md §8.1 c). Its derivative is
/// `2·clamp(diff, −δ, δ)`.
pub fn critic_loss_term<F: Float>(diff: F, huber_delta: Option<F>) -> F {
    match huber_delta {
        Some(delta) if diff.abs() > delta => delta * (F::from_f64(2.0) * diff.abs() - delta),
        _ => diff * diff,
    }
}

/// `[obs; a]` per sample into `x`: `(d + k) × batch` column-major, `k` floats per action.
fn concat_obs_action<F: Float>(obs: &[F], action: &[F], d: usize, k: usize, x: &mut Vec<F>) {
    x.clear();
    for (o, a) in obs.chunks_exact(d).zip(action.chunks_exact(k)) {
        extend_short(x, o);
        extend_short(x, a);
    }
}

impl<F: Float> Critic<F> {
    fn new(sizes: Vec<usize>, rng: &mut Stream) -> Critic<F> {
        let net = Mlp::new(sizes, OutputActivation::Identity, rng);
        Critic { target: net.clone(), opt: Adam::new(net.params.len()), net }
    }

    /// One regression step of `Q(s, a)` towards `y`; returns the mean loss (squared error, or
    /// Huber with `huber_delta`, [`critic_loss_term`]).
    #[allow(clippy::too_many_arguments)]
    fn regress(
        &mut self,
        x: &[F],
        y: &[F],
        lr: f64,
        clip: f64,
        huber_delta: Option<f64>,
        polyak: Option<f64>,
        round: u64,
        name: &str,
        sc: &mut Scratch<F>,
    ) -> Result<f64> {
        let batch = y.len();
        self.net.forward_into(x, batch, &mut sc.tape_q);
        let q = sc.tape_q.output();
        let mut loss = F::ZERO;
        let (two, n) = (F::from_f64(2.0), F::from_f64(batch as f64));
        sc.dq.clear();
        match huber_delta.map(F::from_f64) {
            None => {
                for s in 0..batch {
                    let diff = q[s] - y[s];
                    loss += diff * diff;
                    sc.dq.push(two * diff / n);
                }
            }
            Some(delta) => {
                for s in 0..batch {
                    let diff = q[s] - y[s];
                    loss += critic_loss_term(diff, Some(delta));
                    sc.dq.push(two * diff.clamp(-delta, delta) / n);
                }
            }
        }
        let loss = loss / n;
        if !loss.is_finite() {
            return Err(Error::NonFinite { round, what: format!("{name} loss") });
        }
        // Written, not added to: no zeroing pass.
        sc.grad.resize(self.net.params.len(), F::ZERO);
        self.net.backward_params_into(&sc.tape_q, &sc.dq, &mut sc.grad, &mut sc.backward);
        // Clipping's scale and the parameters' finiteness check are folded into Adam's loop (the
        // same bits as `clip_grad_norm`, then `Adam::step`, then checking every parameter). With
        // `polyak`, the target's averaging towards the updated parameters (due at the end of this
        // update: nothing reads the target or changes the network in between) happens in the
        // same loop.
        let (_, scale) = clip_scale(&sc.grad, clip);
        let scale = scale.unwrap_or(F::ONE);
        let finite = match polyak {
            None => self.opt.step_scaled(&mut self.net.params, &sc.grad, scale, lr),
            Some(tau) => {
                let target = self.target.params.as_mut_slice();
                self.opt.step_scaled_polyak(&mut self.net.params, &sc.grad, scale, lr, target, tau)
            }
        };
        if !finite {
            return Err(Error::NonFinite { round, what: format!("{name} parameters") });
        }
        Ok(loss.to_f64())
    }
}

impl<F: Float> Learner<F> {
    /// Fresh networks from the run seed's init streams, with one action. The precision is `F`'s
    /// whatever `cfg.precision` says (the caller dispatches on it once, [`crate::train`]).
    pub fn new(cfg: &DdpgConfig, obs_dim: usize, seed: u64) -> Learner<F> {
        Learner::with_action_dim(cfg, obs_dim, 1, seed)
    }

    /// Fresh networks for `action_dim` actions (IASA's two, docs/spec.md §12): the actor has
    /// `action_dim` tanh outputs, the critic `obs_dim + action_dim` inputs.
    pub fn with_action_dim(cfg: &DdpgConfig, obs_dim: usize, action_dim: usize, seed: u64) -> Learner<F> {
        let mut actor_sizes = vec![obs_dim];
        actor_sizes.extend(&cfg.hidden);
        actor_sizes.push(action_dim);
        let mut critic_sizes = vec![obs_dim + action_dim];
        critic_sizes.extend(&cfg.hidden);
        critic_sizes.push(1);
        let actor = Mlp::new(actor_sizes, OutputActivation::Tanh, &mut Stream::new(seed, STREAM_ACTOR_INIT));
        let critic = Critic::new(critic_sizes.clone(), &mut Stream::new(seed, STREAM_CRITIC_INIT));
        let critic2 = match cfg.learner {
            LearnerKind::Ddpg => None,
            LearnerKind::Td3 => Some(Critic::new(critic_sizes, &mut Stream::new(seed, STREAM_CRITIC2_INIT))),
        };
        Learner {
            cfg: DdpgConfig { precision: F::PRECISION, ..cfg.clone() },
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
            critic_cfg: CriticConfig::default(),
            popart: None,
            batch: Batch::default(),
            scratch: Scratch::default(),
        }
    }

    /// The same learner with the critic's loss and value normalisation of `critic` (`[critic]`;
    /// [`Learner::new`] leaves them at their defaults, off).
    pub fn with_critic_config(mut self, critic: &CriticConfig) -> Learner<F> {
        self.critic_cfg = critic.clone();
        self.popart = match critic.value_norm {
            ValueNorm::Off => None,
            ValueNorm::Popart => Some(PopArt::new(critic.popart_beta)),
        };
        self
    }

    /// The actor's outputs per observation (1, or IASA's 2).
    pub fn action_dim(&self) -> usize {
        self.actor.n_out()
    }

    /// Whether the buffer holds enough transitions for one minibatch.
    pub fn can_update(&self) -> bool {
        self.replay.len() >= self.cfg.batch_size
    }

    /// One gradient update on a fresh minibatch. `round` only labels errors.
    pub fn update(&mut self, actor_lr: f64, critic_lr: f64, round: u64) -> Result<UpdateStats> {
        let mut batch = std::mem::take(&mut self.batch);
        let mut sc = std::mem::take(&mut self.scratch);
        let stats = self.update_with(actor_lr, critic_lr, round, &mut batch, &mut sc);
        self.batch = batch;
        self.scratch = sc;
        stats
    }

    fn update_with(
        &mut self,
        actor_lr: f64,
        critic_lr: f64,
        round: u64,
        batch: &mut Batch<F>,
        sc: &mut Scratch<F>,
    ) -> Result<UpdateStats> {
        let d = self.obs_dim;
        let k = self.action_dim();
        let cfg = &self.cfg;
        self.replay.sample(cfg.batch_size, &mut self.replay_rng, batch);
        let n = batch.size;

        // Critic target y = scale·r + γ·(1 − terminal)·Q'(s', μ'(s')); time-limit truncations
        // are not terminal, so they bootstrap (docs/spec.md §1).
        self.actor_target.forward_into(&batch.next_obs, n, &mut sc.tape_a);
        sc.a_next.clear();
        sc.a_next.extend_from_slice(sc.tape_a.output());
        if cfg.learner == LearnerKind::Td3 {
            for a in &mut sc.a_next {
                let eps = target_policy_noise(&mut self.td3_rng, cfg.td3_target_noise, cfg.td3_noise_clip);
                *a = (*a + F::from_f64(eps)).clamp(-F::ONE, F::ONE);
            }
        }
        concat_obs_action(&batch.next_obs, &sc.a_next, d, k, &mut sc.x);
        self.critic.target.forward_into(&sc.x, n, &mut sc.tape_q);
        sc.q_next.clear();
        sc.q_next.extend_from_slice(sc.tape_q.output());
        if let Some(c2) = &self.critic2 {
            c2.target.forward_into(&sc.x, n, &mut sc.tape_q);
            for (q, &q2) in sc.q_next.iter_mut().zip(sc.tape_q.output()) {
                *q = q.min(q2);
            }
        }
        if let Some(p) = &self.popart {
            // The critics learn normalised values; the target is formed in the reward's units.
            p.denormalise(&mut sc.q_next);
        }
        sc.y.clear();
        let (scale, gamma) = (F::from_f64(cfg.reward_scale), F::from_f64(cfg.gamma));
        sc.y.extend((0..n).map(|s| scale * batch.reward[s] + gamma * (F::ONE - batch.terminal[s]) * sc.q_next[s]));
        if let Some(p) = &mut self.popart {
            // ART: fold the targets into the statistics; POP: rescale every critic's output layer
            // (targets included) so its unnormalised outputs stay; then regress on normalised targets.
            let old = p.update(&sc.y);
            p.preserve(&mut self.critic.net, old);
            p.preserve(&mut self.critic.target, old);
            if let Some(c2) = &mut self.critic2 {
                p.preserve(&mut c2.net, old);
                p.preserve(&mut c2.target, old);
            }
            p.normalise(&mut sc.y);
        }

        concat_obs_action(&batch.obs, &batch.action, d, k, &mut sc.x);
        let (x, y) = (std::mem::take(&mut sc.x), std::mem::take(&mut sc.y));
        let (clip, tau) = (cfg.grad_clip_norm, cfg.tau_polyak);
        let huber = match self.critic_cfg.loss {
            CriticLoss::Mse => None,
            CriticLoss::Huber => Some(self.critic_cfg.huber_delta),
        };
        // The targets are averaged on the updates that also step the actor (every one for DDPG,
        // TD3's delayed ones), each inside its network's Adam loop.
        let actor_due = cfg.learner == LearnerKind::Ddpg || (self.updates + 1).is_multiple_of(cfg.td3_policy_delay);
        let polyak = actor_due.then_some(tau);
        let critic_loss = self.critic.regress(&x, &y, critic_lr, clip, huber, polyak, round, "critic", sc);
        let critic_loss = match (critic_loss, &mut self.critic2) {
            (Ok(l), Some(c2)) => {
                c2.regress(&x, &y, critic_lr, clip, huber, polyak, round, "second critic", sc).map(|_| l)
            }
            (r, _) => r,
        };
        (sc.x, sc.y) = (x, y);
        let critic_loss = critic_loss?;
        self.updates += 1;

        let cfg = &self.cfg;
        let mut actor_loss = None;
        if actor_due {
            // Deterministic policy gradient: ∇θ −mean Q(s, μθ(s)); with PopArt the normalised
            // critic's (the same direction, scaled by 1/σ, so the actor's step is scale-free too).
            self.actor.forward_into(&batch.obs, n, &mut sc.tape_a);
            concat_obs_action(&batch.obs, sc.tape_a.output(), d, k, &mut sc.x);
            self.critic.net.forward_into(&sc.x, n, &mut sc.tape_q);
            let n_f = F::from_f64(n as f64);
            let loss = -sc.tape_q.output().iter().copied().sum::<F>() / n_f;
            if !loss.is_finite() {
                return Err(Error::NonFinite { round, what: "actor loss".into() });
            }
            sc.dq.clear();
            sc.dq.resize(n, -F::ONE / n_f);
            sc.da.clear();
            if k == 1 {
                // Only the action's row of the critic's input gradient (row `d` of `[obs; a]`).
                let da = self.critic.net.backward_input_row_into(&sc.tape_q, &sc.dq, d, &mut sc.backward);
                sc.da.extend_from_slice(da);
            } else {
                // The action rows `d..d + k` of the whole input gradient, per sample in order.
                let g = self.critic.net.backward_into(&sc.tape_q, &sc.dq, None, true, &mut sc.backward);
                let g = g.expect("the input gradient was asked for");
                for col in g.chunks_exact(d + k) {
                    sc.da.extend_from_slice(&col[d..]);
                }
            }
            sc.grad.resize(self.actor.params.len(), F::ZERO);
            self.actor.backward_params_into(&sc.tape_a, &sc.da, &mut sc.grad, &mut sc.backward);
            let (_, scale) = clip_scale(&sc.grad, cfg.grad_clip_norm);
            let target = self.actor_target.params.as_mut_slice();
            if !self.actor_opt.step_scaled_polyak(
                &mut self.actor.params,
                &sc.grad,
                scale.unwrap_or(F::ONE),
                actor_lr,
                target,
                tau,
            ) {
                return Err(Error::NonFinite { round, what: "actor parameters".into() });
            }
            actor_loss = Some(loss.to_f64());
            // The three targets were averaged inside the Adam loops (`Adam::step_scaled_polyak`),
            // with the same bits as `Mlp::polyak_from` after this point.
        }
        Ok(UpdateStats { critic_loss, actor_loss })
    }

    /// The parameter vectors in digest order: actor, critic, actor target, critic target, then
    /// (TD3 only) second critic and its target.
    pub fn param_vectors(&self) -> Vec<&[F]> {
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
